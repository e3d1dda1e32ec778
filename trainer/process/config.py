"""Processing settings (configs/process.yaml). Constants of the DexWild release are the defaults."""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from typing import Literal

from trainer.process.retarget import RetargetConfig
from trainer.process.tracking import TrackingConfig


@dataclass(kw_only=True)
class FilterConfig:
    """Why an episode is left out of the dataset (it always stays in the raw store)."""

    min_tracked_share: float = 0.75  # DexWild: wrist tracked in at least 75% of the episode
    min_duration_s: float = 2.0
    max_glove_gap_s: float = 0.25  # a longer silence of the glove is a dropout
    min_motion_m: float = 0.03  # the wrist must move at least this far (path extent) in the episode


@dataclass(kw_only=True)
class ProcessConfig:
    policy_hz: float = 30.0
    image_size: int = 224
    image_tolerance_ms: float = 20.0  # nearest palm frame must be this close to a policy step
    jpeg_quality: int = 90
    hand: Literal["leap_v1", "leap_v2"] = "leap_v2"
    history_single: int = 1  # proprio horizon (steps of EE position history), one hand
    history_bimanual: int = 3
    clip_percentiles: tuple[float, float] = (2.0, 97.0)
    smooth_sigma_steps: float = 2.0
    filters: FilterConfig = field(default_factory=FilterConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)

    def episode_fingerprint(self) -> str:
        """Hash of everything that changes one episode's processing (reruns skip matching work)."""
        data = asdict(self)
        for dataset_level in ("clip_percentiles", "smooth_sigma_steps", "history_single", "history_bimanual"):
            data.pop(dataset_level)
        return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:16]
