"""Dataset-wide steps and the dataset store (zarr v3, readable without this project's code).

From the kept episodes of one embodiment and set of hands: each wrist trajectory is smoothed where
it is (Savitzky-Golay; tracking outliers were already filled like gaps, per episode), the policy's
state and action are built from it (trainer.process.representation), and the action's per-step
relative wrist motion is clipped at the dataset's percentiles. The absolute poses (`ee_pose`) and
the state stay anchored to the tracked trajectory: clipping a step never moves the poses after it.
Everything is written with normalization statistics. Layout: docs/FORMAT.md, "Training dataset".
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import zarr
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from contract.hands import joint_names
from trainer.process.config import ProcessConfig
from trainer.process.dataset_builds import current, new_build, publish
from trainer.process.episode import EpisodeOutcome
from trainer.process.images import unpack
from trainer.process.representation import build_action, build_state, matrices, rot6d
from trainer.process.trajectory import clip_steps, percentile_bounds, relative_steps, savgol_smooth

FORMAT = "dexwild-dataset"
VERSION = 1
ROWS_PER_CHUNK = 1024
IMAGE_BYTES_PER_CHUNK = 4 * 2**20
ImageSource = Callable[[EpisodeOutcome, str], "tuple[np.ndarray, np.ndarray]"]  # (JPEGs end to end, offsets)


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
    truth: dict[str, Any] = field(default_factory=dict)  # errors against simulated truth (runner, fidelity.py)
    wrist_outliers: int = 0  # tracking frames the episodes filled as outliers (all hands)


def dataset_name(embodiment: str, sides: list[str]) -> str:
    return f"{embodiment}-{'-'.join(sides) if len(sides) == 1 else 'bimanual'}"


def _stats(x: np.ndarray) -> dict[str, list[float]]:
    if not len(x):
        return {"min": [], "max": [], "mean": [], "std": []}
    return {k: getattr(np, k)(x, axis=0).astype(float).tolist() for k in ("min", "max", "mean", "std")}


def _smooth_wrists(o: EpisodeOutcome, config: ProcessConfig) -> tuple[np.ndarray, np.ndarray]:
    """(T, S, 3), (T, S, 4): each hand's wrist trajectory smoothed in place (never re-integrated)."""
    P, Q = np.empty_like(o.arrays["p"]), np.empty_like(o.arrays["quat"])
    for s in range(P.shape[1]):
        P[:, s], Q[:, s] = savgol_smooth(o.arrays["p"][:, s], o.arrays["quat"][:, s],
                                         config.wrist_smooth_window_steps, config.wrist_smooth_order)
    return P, Q


def _pose9(steps: np.ndarray) -> np.ndarray:
    """(N, 6) position delta + rotation vector -> (N, 9) position + 6-D rotation, as in the action."""
    return np.concatenate([steps[:, :3], rot6d(Rotation.from_rotvec(steps[:, 3:]).as_matrix())], axis=1)


def _clip_action(action: np.ndarray, steps: list[np.ndarray], bounds: list[tuple[np.ndarray, np.ndarray]],
                 n_joints: int) -> tuple[np.ndarray, int, list[np.ndarray]]:
    """Clip the relative wrist motion of each step's action (per hand, per dimension of position
    delta and rotation vector) into the dataset's bounds. Only rows with a clipped value are
    rewritten; the last row ('stay') is no motion. Returns the action, the number of values moved
    onto a bound, and the clipped steps per hand."""
    action = action.copy()
    width = 9 + n_joints
    moved, after = 0, []
    for s, (st, b) in enumerate(zip(steps, bounds)):
        clipped, n = clip_steps(st, b)
        moved += n
        after.append(clipped)
        rows = np.flatnonzero((clipped != st).any(axis=1))
        action[rows, s * width : s * width + 9] = _pose9(clipped[rows])
    return action, moved, after


def _columns(outcomes: list[EpisodeOutcome], config: ProcessConfig, history: int
             ) -> tuple[dict[str, np.ndarray], int, np.ndarray, np.ndarray]:
    """The per-step arrays of all episodes, the number of clipped action values, and the relative
    wrist steps before and after clipping (for the report)."""
    smoothed = [_smooth_wrists(o, config) for o in outcomes]
    steps = [[relative_steps(P[:, s], Q[:, s]) for s in range(P.shape[1])] for P, Q in smoothed]
    n_sides = smoothed[0][0].shape[1]
    bounds = [percentile_bounds([st[s] for st in steps], *config.clip_percentiles) for s in range(n_sides)]
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("action", "state", "ee_pose", "hand_joints", "valid", "t_ns")}
    clipped, after = 0, []
    for o, (P, Q), st in zip(outcomes, smoothed, steps):
        R = matrices(Q)
        # Joint targets are smoothed too: retargeting can switch between near-equal solutions of a
        # straight finger from one frame to the next.
        J = gaussian_filter1d(o.arrays["joints"], config.smooth_sigma_steps, axis=0, mode="nearest") \
            if config.smooth_sigma_steps > 0 else o.arrays["joints"]
        action, n, st_after = _clip_action(build_action(P, R, J), st, bounds, J.shape[-1])
        clipped += n
        after += st_after
        cols["action"].append(action)
        cols["state"].append(build_state(P, R, history))
        cols["ee_pose"].append(np.concatenate([P, rot6d(R)], axis=-1).reshape(len(P), -1))
        cols["hand_joints"].append(J.reshape(len(J), -1))
        cols["valid"].append(o.arrays["valid"])
        cols["t_ns"].append(o.arrays["t_ns"])
    before = np.vstack([x for st in steps for x in st] or [np.zeros((0, 6))])
    return {k: np.concatenate(v) for k, v in cols.items()}, clipped, before, np.vstack(after or [np.zeros((0, 6))])


def held_images(outcome: EpisodeOutcome, camera: str) -> tuple[np.ndarray, np.ndarray]:
    """An ImageSource for outcomes that carry their images (fresh from process_episode)."""
    return outcome.images[camera]


def _write_camera(group: zarr.Group, outcomes: list[EpisodeOutcome], camera: str, images: ImageSource) -> None:
    """One camera's frames of every episode, in order, as `data` (the JPEGs end to end) and
    `offsets`. Episodes are fetched one at a time and written in whole chunks as they fill, so a
    build holds one episode's frames and one chunk, never the dataset's images."""
    data = group.create_array("data", shape=(0,), dtype=np.uint8, chunks=(IMAGE_BYTES_PER_CHUNK,),
                              compressors=None,  # JPEG: no gain
                              config={"write_empty_chunks": True})  # frames are never all zeros: skip checking each chunk
    offsets, carry, written = [np.zeros(1, np.int64)], np.zeros(0, np.uint8), 0
    for o in outcomes:
        blob, off = images(o, camera)
        if len(off) != len(o.arrays["valid"]) + 1 or int(off[-1]) != len(blob):
            raise ValueError(f"episode {o.episode_id}: the {camera} frames do not match its steps")
        offsets.append(off[1:] + written + len(carry))
        buf = np.concatenate([carry, blob])
        del blob
        whole = len(buf) - len(buf) % IMAGE_BYTES_PER_CHUNK
        if whole:  # chunk-aligned writes: no chunk is read back and rewritten
            data.resize((written + whole,))
            data[written:written + whole] = buf[:whole]
            written += whole
        carry = buf[whole:].copy()  # less than a chunk, for the next episode's first write
    if len(carry):
        data.resize((written + len(carry),))
        data[written:] = carry
    group.create_array("offsets", data=np.concatenate(offsets), chunks=(ROWS_PER_CHUNK * 8,))


def write_dataset(path: Path, outcomes: list[EpisodeOutcome], config: ProcessConfig, extra: dict[str, Any] | None = None,
                  images: ImageSource = held_images, frames_key: str | None = None) -> DatasetSummary:
    """Write one dataset store from kept episodes of the same embodiment and hands (a new build of
    `path`). `images(outcome, camera)` gives an episode's frames of one camera when they are
    written: the runner reads them from its cache then, so that outcomes need not carry them.
    `frames_key` names those frames (the runner's: the episodes' ids and cached sha256s); when the
    current build has the same key and holds the same per-step arrays and attributes as this one
    would, it is kept as it is and nothing is written (a run that changed another dataset)."""
    outcomes = sorted(outcomes, key=lambda o: o.episode_id)
    first = outcomes[0]
    sides, cams = first.stats["sides"], first.stats["cameras"]
    history = config.history_single if len(sides) == 1 else config.history_bimanual
    cols, clipped, before, after = _columns(outcomes, config, history)
    data = {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in cols.items()}
    outliers = sum(int(n) for o in outcomes for n in o.stats.get("wrist_outliers", {}).values())
    ends = np.cumsum([len(o.arrays["valid"]) for o in outcomes]).astype(np.int64)
    valid = data["valid"]
    attrs = {
        "format": FORMAT, "version": VERSION,
        "embodiment": first.stats["embodiment"], "sides": sides, "hand": config.hand,
        "joint_names": list(joint_names(config.hand)), "cameras": cams,
        "policy_hz": config.policy_hz, "image_size": config.image_size, "history": history,
        "episode_ids": [o.episode_id for o in outcomes], "tasks": [o.stats.get("task", "") for o in outcomes],
        "normalization": {"action": _stats(cols["action"][valid]), "state": _stats(cols["state"][valid])},
        "clip_percentiles": list(config.clip_percentiles), "clipped_values": clipped,
        "smooth_sigma_steps": config.smooth_sigma_steps, "wrist_smooth_window_steps": config.wrist_smooth_window_steps,
        "wrist_smooth_order": config.wrist_smooth_order, "wrist_outliers": outliers,
        **({"frames_key": frames_key} if frames_key else {}), **(extra or {}),
    }
    summary = DatasetSummary(path, len(outcomes), int(ends[-1]), data["action"].shape[1], data["state"].shape[1],
                             clipped, before, after, wrist_outliers=outliers)
    if frames_key and _same_build(path, data, ends, attrs):
        return summary
    # A build of its own, swapped in by replacing the link at `path`: a reader, or a run killed at
    # any point, never finds a half-written dataset there, and a training run keeps reading the
    # build it opened (trainer/process/dataset_builds.py).
    build = new_build(path)
    try:
        root = zarr.open_group(str(build.folder), mode="w")
        grp = root.require_group("data")
        for k, arr in data.items():
            grp.create_array(k, data=arr, chunks=(ROWS_PER_CHUNK,) + arr.shape[1:])
        meta = root.require_group("meta")
        meta.create_array("episode_ends", data=ends, chunks=(max(1, len(ends)),))
        group = root.require_group("images")
        for c in cams:
            _write_camera(group.require_group(c), outcomes, c, images)
        root.attrs.update(attrs)
    except BaseException:
        build.abandon()
        raise
    publish(path, build)
    return summary


def _same_build(path: Path, data: dict[str, np.ndarray], ends: np.ndarray, attrs: dict[str, Any]) -> bool:
    """Whether the current build of `path` is what writing these would give: the same attributes
    (its frames key among them) and the same per-step arrays, value for value."""
    if current(path) is None:
        return False
    try:
        root = zarr.open_group(str(path), mode="r")
        if dict(root.attrs) != json.loads(json.dumps(attrs)):
            return False
        if not np.array_equal(root["meta"]["episode_ends"][:], ends):
            return False
        return all(root["data"][k].dtype == v.dtype and np.array_equal(root["data"][k][:], v) for k, v in data.items())
    except (KeyError, OSError, ValueError):  # incomplete or damaged: write it again
        return False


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


__all__ = ["Dataset", "DatasetSummary", "ImageSource", "dataset_name", "held_images", "write_dataset", "unpack"]
