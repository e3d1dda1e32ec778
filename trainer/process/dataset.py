"""Dataset-wide steps and the dataset store (zarr v3, readable without this project's code).

From the kept episodes of one embodiment and set of hands: per-step relative wrist motions are
clipped at the dataset's percentiles, the trajectory re-integrated and Gaussian-smoothed, then the
policy's state and action are built (trainer.process.representation) and everything is written with
normalization statistics. Layout: docs/FORMAT.md, "Training dataset".
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from scipy.ndimage import gaussian_filter1d

from recorder.format.hardware import joint_names
from trainer.process.config import ProcessConfig
from trainer.process.episode import EpisodeOutcome
from trainer.process.images import unpack
from trainer.process.representation import build_action, build_state, matrices, rot6d
from trainer.process.trajectory import clip_steps, gaussian_smooth, integrate_steps, percentile_bounds, relative_steps

FORMAT = "dexwild-dataset"
VERSION = 1
ROWS_PER_CHUNK = 1024
IMAGE_BYTES_PER_CHUNK = 4 * 2**20


@dataclass
class DatasetSummary:
    path: Path
    episodes: int
    steps: int
    action_dim: int
    state_dim: int
    clipped_values: int
    steps_before_clip: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 6)))
    steps_after_clip: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 6)))


def dataset_name(embodiment: str, sides: list[str]) -> str:
    return f"{embodiment}-{'-'.join(sides) if len(sides) == 1 else 'bimanual'}"


def _stats(x: np.ndarray) -> dict[str, list[float]]:
    if not len(x):
        return {"min": [], "max": [], "mean": [], "std": []}
    return {k: getattr(np, k)(x, axis=0).astype(float).tolist() for k in ("min", "max", "mean", "std")}


def _clean(outcomes: list[EpisodeOutcome], config: ProcessConfig) -> tuple[list[tuple[np.ndarray, np.ndarray]], int, np.ndarray, np.ndarray]:
    """Per episode: clipped, re-integrated, smoothed (p, quat) of shape (T, S, 3|4)."""
    n_sides = outcomes[0].arrays["p"].shape[1]
    lo_pct, hi_pct = config.clip_percentiles
    steps = {s: [relative_steps(o.arrays["p"][:, s], o.arrays["quat"][:, s]) for o in outcomes] for s in range(n_sides)}
    bounds = {s: percentile_bounds(steps[s], lo_pct, hi_pct) for s in range(n_sides)}
    cleaned, clipped_total, after = [], 0, []
    for i, o in enumerate(outcomes):
        P, Q = np.empty_like(o.arrays["p"]), np.empty_like(o.arrays["quat"])
        for s in range(n_sides):
            st, n = clip_steps(steps[s][i], bounds[s])
            clipped_total += n
            after.append(st)
            p, q = integrate_steps(o.arrays["p"][0, s], o.arrays["quat"][0, s], st)
            P[:, s], Q[:, s] = gaussian_smooth(p, q, config.smooth_sigma_steps)
        cleaned.append((P, Q))
    before = np.vstack([x for v in steps.values() for x in v if len(x)] or [np.zeros((0, 6))])
    return cleaned, clipped_total, before, np.vstack(after or [np.zeros((0, 6))])


def write_dataset(path: Path, outcomes: list[EpisodeOutcome], config: ProcessConfig, extra: dict[str, Any] | None = None) -> DatasetSummary:
    """Write one dataset store from kept episodes of the same embodiment and hands (replaces `path`)."""
    outcomes = sorted(outcomes, key=lambda o: o.episode_id)
    first = outcomes[0]
    sides, cams = first.stats["sides"], first.stats["cameras"]
    history = config.history_single if len(sides) == 1 else config.history_bimanual
    cleaned, clipped, before, after = _clean(outcomes, config)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("action", "state", "ee_pose", "hand_joints", "valid", "t_ns")}
    for o, (P, Q) in zip(outcomes, cleaned):
        R = matrices(Q)
        # Joint targets are smoothed like the wrist: retargeting can switch between near-equal
        # solutions of a straight finger from one frame to the next.
        J = gaussian_filter1d(o.arrays["joints"], config.smooth_sigma_steps, axis=0, mode="nearest") \
            if config.smooth_sigma_steps > 0 else o.arrays["joints"]
        cols["action"].append(build_action(P, R, J))
        cols["state"].append(build_state(P, R, history))
        cols["ee_pose"].append(np.concatenate([P, rot6d(R)], axis=-1).reshape(len(P), -1))
        cols["hand_joints"].append(J.reshape(len(J), -1))
        cols["valid"].append(o.arrays["valid"])
        cols["t_ns"].append(o.arrays["t_ns"])
    data = {k: np.concatenate(v) for k, v in cols.items()}
    ends = np.cumsum([len(o.arrays["valid"]) for o in outcomes]).astype(np.int64)
    valid = data["valid"]
    tmp = path.with_name(path.name + ".writing")
    if tmp.exists():
        shutil.rmtree(tmp)
    root = zarr.open_group(str(tmp), mode="w")
    grp = root.require_group("data")
    for k, v in data.items():
        arr = v.astype(np.float32) if v.dtype == np.float64 else v
        grp.create_array(k, data=arr, chunks=(ROWS_PER_CHUNK,) + arr.shape[1:])
    meta = root.require_group("meta")
    meta.create_array("episode_ends", data=ends, chunks=(max(1, len(ends)),))
    images = root.require_group("images")
    for c in cams:
        blobs = [o.images[c] for o in outcomes]
        flat = np.concatenate([b[0] for b in blobs]) if blobs else np.zeros(0, np.uint8)
        offs, base = [np.zeros(1, np.int64)], 0
        for d, off in blobs:
            offs.append(off[1:] + base)
            base += len(d)
        g = images.require_group(c)
        g.create_array("data", data=flat, chunks=(IMAGE_BYTES_PER_CHUNK,), compressors=None)  # JPEG: no gain
        g.create_array("offsets", data=np.concatenate(offs), chunks=(ROWS_PER_CHUNK * 8,))
    root.attrs.update({
        "format": FORMAT, "version": VERSION,
        "embodiment": first.stats["embodiment"], "sides": sides, "hand": config.hand,
        "joint_names": list(joint_names(config.hand)), "cameras": cams,
        "policy_hz": config.policy_hz, "image_size": config.image_size, "history": history,
        "episode_ids": [o.episode_id for o in outcomes], "tasks": [o.stats.get("task", "") for o in outcomes],
        "normalization": {"action": _stats(data["action"][valid]), "state": _stats(data["state"][valid])},
        "clip_percentiles": list(config.clip_percentiles), "clipped_values": clipped,
        "smooth_sigma_steps": config.smooth_sigma_steps,
        **(extra or {}),
    })
    if path.exists():
        shutil.rmtree(path)  # a derived dataset, rebuilt from the cache; raw episodes are elsewhere
    tmp.rename(path)
    return DatasetSummary(path, len(outcomes), int(ends[-1]), data["action"].shape[1], data["state"].shape[1],
                          clipped, before, after)


class Dataset:
    """Reads a dataset store back (tests, report, later the training loader)."""

    def __init__(self, path: Path) -> None:
        self.root = zarr.open_group(str(path), mode="r")
        self.attrs = dict(self.root.attrs)
        if self.attrs.get("format") != FORMAT:
            raise ValueError(f"{path} is not a {FORMAT} store")

    def array(self, name: str) -> np.ndarray:
        return self.root["data"][name][:]

    @property
    def episode_ends(self) -> np.ndarray:
        return self.root["meta"]["episode_ends"][:]

    def image(self, camera: str, index: int) -> bytes:
        g = self.root["images"][camera]
        off = g["offsets"][index : index + 2]
        return bytes(g["data"][int(off[0]) : int(off[1])])

    def describe(self) -> str:
        return json.dumps({k: v for k, v in self.attrs.items() if k != "normalization"}, indent=1)


__all__ = ["Dataset", "DatasetSummary", "dataset_name", "write_dataset", "unpack"]
