"""Per-dataset normalization of actions and states to [-1, 1] by min/max (Diffusion Policy's choice).

Each dataset gets its own Normalizer, fitted over its valid samples: the action statistics over the
real (unmasked) steps of the relative action chunks the loader builds (wider than the stored
per-step `action`, since a chunk reaches up to Ta steps ahead), the state over the state rows of
the samples. A dimension whose range is under RANGE_EPS (a constant one) is only centred, not
scaled, so it maps to 0 and never divides by ~0. Works on numpy arrays and torch tensors (any
device); serialises to a plain dict for checkpoints.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch

from trainer.data.replay import DataError, ReplayBuffer
from trainer.data.samples import Poses, action_chunks, state_rows

RANGE_EPS = 1e-4  # Diffusion Policy's range_eps for its "limits" normalizer (a fact, not its code)
FIELDS = ("action", "state")
STATS_BLOCK = 2048  # starts per block when fitting: bounds memory to ~block * Ta * action_dim floats
Array = TypeVar("Array", np.ndarray, torch.Tensor)


@dataclass
class Range:
    """Per-dimension min and max of one field."""

    min: np.ndarray
    max: np.ndarray

    def __post_init__(self) -> None:
        self.min, self.max = np.asarray(self.min, np.float64), np.asarray(self.max, np.float64)
        if self.min.shape != self.max.shape or self.min.ndim != 1 or not np.all(np.isfinite(self.min)) \
                or not np.all(np.isfinite(self.max)) or np.any(self.max < self.min):
            raise DataError(f"normalizer range malformed: min {self.min.shape}, max {self.max.shape} "
                            f"(need two finite 1-D lists with min <= max)")
        span = self.max - self.min
        constant = span < RANGE_EPS
        self.scale = np.where(constant, 1.0, 2.0 / np.where(constant, 1.0, span))
        self.center = (self.max + self.min) / 2


def _like(x: Array, v: np.ndarray) -> Any:
    if isinstance(x, torch.Tensor):
        return torch.as_tensor(v, dtype=x.dtype, device=x.device)
    return v.astype(x.dtype if np.issubdtype(x.dtype, np.floating) else np.float32)


class Normalizer:
    """`normalize(field, x)` / `unnormalize(field, x)` for field "action" or "state" (last axis = dims)."""

    def __init__(self, ranges: dict[str, Range], name: str = "", embodiment: str = "") -> None:
        missing = [f for f in FIELDS if f not in ranges]
        if missing:
            raise DataError(f"normalizer has no {', '.join(missing)} range (a foreign or damaged checkpoint?)")
        self.ranges, self.name, self.embodiment = ranges, name, embodiment

    def dim(self, field: str) -> int:
        return len(self._range(field).min)

    def _range(self, field: str) -> Range:
        if field not in self.ranges:
            raise DataError(f"normalizer has no field {field!r} (known: {', '.join(self.ranges)})")
        return self.ranges[field]

    def _check(self, field: str, x: Any) -> Range:
        r = self._range(field)
        if x.shape[-1] != len(r.min):
            raise DataError(f"{field} has {x.shape[-1]} dims, the {self.name or 'dataset'} normalizer {len(r.min)}")
        return r

    def normalize(self, field: str, x: Array) -> Array:
        r = self._check(field, x)
        return (x - _like(x, r.center)) * _like(x, r.scale)

    def unnormalize(self, field: str, x: Array) -> Array:
        r = self._check(field, x)
        return x / _like(x, r.scale) + _like(x, r.center)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "minmax", "version": 1, "name": self.name, "embodiment": self.embodiment,
                **{f: {"min": r.min.tolist(), "max": r.max.tolist()} for f, r in self.ranges.items()}}

    @classmethod
    def from_dict(cls, d: Any) -> Normalizer:
        if not isinstance(d, dict) or d.get("kind") != "minmax":
            raise DataError("not a normalizer dict (need kind 'minmax'; a foreign or damaged checkpoint?)")
        try:
            ranges = {f: Range(d[f]["min"], d[f]["max"]) for f in FIELDS}
        except (KeyError, TypeError, ValueError) as e:
            raise DataError(f"normalizer dict malformed ({type(e).__name__}: {e}); a foreign or damaged checkpoint?") from None
        return cls(ranges, str(d.get("name", "")), str(d.get("embodiment", "")))


def fit_normalizer(buffer: ReplayBuffer, starts: np.ndarray, action_horizon: int, proprio_horizon: int) -> Normalizer:
    """Min/max of the chunked relative actions (real steps) and of the state rows of `starts`."""
    if not len(starts):
        raise DataError(f"{buffer.path}: no valid samples to compute normalization statistics from")
    poses = Poses(buffer.array("ee_pose"), buffer.array("hand_joints"), len(buffer.sides))
    valid, ends = buffer.array("valid"), buffer.episode_ends
    lo = np.full(buffer.action_dim, np.inf)
    hi = np.full(buffer.action_dim, -np.inf)
    for i in range(0, len(starts), STATS_BLOCK):
        chunk, mask = action_chunks(poses, starts[i : i + STATS_BLOCK], valid, ends, action_horizon)
        real = chunk[mask]
        lo, hi = np.minimum(lo, real.min(axis=0)), np.maximum(hi, real.max(axis=0))
    st = state_rows(buffer.array("state"), starts, ends, proprio_horizon).reshape(-1, buffer.state_dim)
    ranges = {"action": Range(lo, hi), "state": Range(st.min(axis=0), st.max(axis=0))}
    return Normalizer(ranges, buffer.path.name, buffer.embodiment)
