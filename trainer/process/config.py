"""Processing settings (configs/process.yaml). Constants of the DexWild release are the defaults."""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from typing import Literal

from contract.quality import QualityThresholds
from trainer.process.retarget import RetargetConfig
from trainer.process.tracking import TrackingConfig
from trainer.process.trajectory import OutlierConfig, check_ranges

# Settings used only when a dataset is written from the cached episodes: changing them rebuilds the
# datasets without reprocessing any episode. Everything else is in the episode fingerprint.
DATASET_LEVEL = ("clip_percentiles", "smooth_sigma_steps", "wrist_smooth_window_steps", "wrist_smooth_order",
                 "history_single", "history_bimanual")


@dataclass(kw_only=True)
class FilterConfig:
    """Why an episode is left out of the dataset (it always stays in the raw store). The first three
    are the verdict the collector's window forecasts too (contract/quality.py holds the defaults)."""

    min_tracked_share: float = QualityThresholds.min_tracked_share
    min_duration_s: float = QualityThresholds.min_duration_s
    max_glove_gap_s: float = QualityThresholds.max_glove_gap_s
    min_motion_m: float = 0.03  # the wrist must move at least this far (path extent) in the episode
    # Tracking gaps are filled (linear + SLERP) up to this long; steps inside a longer gap are marked
    # invalid instead: a straight line across a second of hidden reaching is not a demonstration.
    max_fill_gap_s: float = 0.4

    def thresholds(self) -> QualityThresholds:
        return QualityThresholds(min_tracked_share=self.min_tracked_share, min_duration_s=self.min_duration_s,
                                 max_glove_gap_s=self.max_glove_gap_s)

    def __post_init__(self) -> None:
        check_ranges(self, {"min_tracked_share": (0.0, 1.0), "min_duration_s": (0.0, 3600.0),
                            "max_glove_gap_s": (0.0, 60.0), "min_motion_m": (0.0, 10.0), "max_fill_gap_s": (0.0, 60.0)})


@dataclass(kw_only=True)
class ProcessConfig:
    policy_hz: float = 30.0
    image_size: int = 224
    image_tolerance_ms: float = 20.0  # nearest palm frame must be this close to a policy step
    jpeg_quality: int = 90
    hand: Literal["leap_v1", "leap_v2"] = "leap_v2"
    history_single: int = 1  # proprio horizon (steps of EE position history), one hand
    history_bimanual: int = 3
    # The action's per-step relative wrist motion is clipped to these dataset percentiles (DexWild:
    # 2nd-97th); absolute poses and the state are never clipped. (0, 100): no clipping.
    clip_percentiles: tuple[float, float] = (2.0, 97.0)
    # Gaussian smoothing of the hand joint targets, in policy steps. DexWild's sigma of 2 frames was at
    # the 60 fps of its cameras: 1 step at 30 Hz. (2 steps raise the fingertip p95 from 6.6 to 15 mm.)
    smooth_sigma_steps: float = 1.0
    # Savitzky-Golay smoothing of the wrist pose: window (policy steps, odd; 1: none) and order.
    wrist_smooth_window_steps: int = 11
    wrist_smooth_order: int = 3
    outliers: OutlierConfig = field(default_factory=OutlierConfig)  # tracked wrist poses filled like gaps
    filters: FilterConfig = field(default_factory=FilterConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)

    def __post_init__(self) -> None:
        check_ranges(self, {"smooth_sigma_steps": (0.0, 30.0), "wrist_smooth_window_steps": (1, 61),
                            "wrist_smooth_order": (1, 5)})
        lo, hi = self.clip_percentiles
        if not 0.0 <= lo < hi <= 100.0:
            raise ValueError(f"clip_percentiles: need 0 <= low < high <= 100, got {list(self.clip_percentiles)}")
        if self.wrist_smooth_window_steps % 2 == 0:
            raise ValueError(f"wrist_smooth_window_steps: must be odd, got {self.wrist_smooth_window_steps}")

    def episode_fingerprint(self) -> str:
        """Hash of everything that changes one episode's processing (reruns skip matching work)."""
        data = asdict(self)
        for dataset_level in DATASET_LEVEL:
            data.pop(dataset_level)
        return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]
