"""Synthetic kept episodes as processing leaves them, and the frames a dataset holds, for the
dataset writer's and reader's tests."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from contract.hands import joint_names
from trainer.process.config import ProcessConfig
from trainer.process.dataset import Dataset
from trainer.process.episode import KEPT, EpisodeOutcome
from trainer.process.images import pack

CAMERAS = ["right_palm_thumb", "right_palm_pinky"]


def kept_episode(episode_id: str, steps: int, seed: int, config: ProcessConfig) -> tuple[EpisodeOutcome, dict[str, list[bytes]]]:
    """A kept one-hand episode with frames of varying size (as JPEGs vary) and a few invalid steps
    without frames; also the frames themselves, per camera."""
    rng = np.random.default_rng(seed)
    valid = rng.random(steps) > 0.05
    frames = {c: [rng.bytes(int(rng.integers(5_000, 15_000))) if v else b"" for v in valid] for c in CAMERAS}
    out = EpisodeOutcome(episode_id, KEPT, [], {"embodiment": "human", "sides": ["right"], "cameras": CAMERAS,
                                                "steps": steps, "invalid_steps": int((~valid).sum()), "task": "t"})
    n_joints = len(joint_names(config.hand))
    out.arrays = {
        "t_ns": 1_780_000_000_000_000_000 + np.arange(steps, dtype=np.int64) * 33_333_333, "valid": valid,
        "p": (np.cumsum(rng.normal(0, 0.002, (steps, 3)), axis=0) + [0.4, 0.0, 0.3])[:, None, :],
        "quat": Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.01, (steps, 3)), axis=0)).as_quat()[:, None, :],
        "joints": rng.uniform(0.0, 1.0, (steps, 1, n_joints)),
    }
    out.images = {c: pack(frames[c]) for c in CAMERAS}
    return out, frames


def frames_back(path: Path) -> dict[str, dict[str, list[bytes]]]:
    """Per episode and camera, the frames as the dataset holds them (each array read once)."""
    ds = Dataset(path)
    ends = ds.episode_ends
    cams = {c: (ds.root["images"][c]["data"][:].tobytes(), ds.root["images"][c]["offsets"][:]) for c in ds.attrs["cameras"]}
    out: dict[str, dict[str, list[bytes]]] = {}
    for i, eid in enumerate(ds.attrs["episode_ids"]):
        rows = range(int(ends[i - 1]) if i else 0, int(ends[i]))
        out[eid] = {c: [data[off[k]:off[k + 1]] for k in rows] for c, (data, off) in cams.items()}
    return out
