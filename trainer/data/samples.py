"""Training windows from one dataset: sample starts, the relative action chunk with its mask, the
state rows (docs/TRAINING.md, "Data").

A sample starts at a valid step t. Its action chunk holds, for k = 0 .. Ta-1 and per hand, the EE
pose at t+k+1 relative to the pose at t (position in t's frame, 6-D rotation = first two rows of
R_t^T R_{t+k+1}), then the hand joint targets at t+k+1: composed from `data/ee_pose` and
`data/hand_joints`, never by summing per-step deltas (the stored per-step `action` is clipped,
the poses are not). Mask:
- past the episode's end the chunk repeats the episode's last step (the last real action) and is
  masked out;
- a step inside the episode that is not valid (no palm frame, or inside a long tracking gap whose
  filled pose is not what the hand did) keeps its stored values but is masked out as well.
Starts need at least one real (unmasked) step, so an episode's last step is never a start.
"""
from __future__ import annotations

import numpy as np

from trainer.process.representation import rot6d, rot6d_to_matrix

STARTS_BLOCK = 65536  # starts checked at once by sample_starts (bounds its index to ~block * Ta ints)


class Poses:
    """A dataset's per-step EE poses and joints, per hand: p (N, S, 3), R (N, S, 3, 3), joints (N, S, J)."""

    def __init__(self, ee_pose: np.ndarray, hand_joints: np.ndarray, n_sides: int) -> None:
        n = len(ee_pose)
        e = np.asarray(ee_pose, np.float64).reshape(n, n_sides, 9)
        self.p = e[..., :3]
        self.R = rot6d_to_matrix(e[..., 3:])
        self.joints = np.asarray(hand_joints, np.float64).reshape(n, n_sides, -1)


def episode_last(episode_ends: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Index of the last step of each step's episode."""
    ep = np.searchsorted(episode_ends, steps, side="right")
    return np.asarray(episode_ends, np.int64)[ep] - 1


def episode_first(episode_ends: np.ndarray, steps: np.ndarray) -> np.ndarray:
    ep = np.searchsorted(episode_ends, steps, side="right")
    return np.concatenate([[0], np.asarray(episode_ends, np.int64)])[ep]


def chunk_targets(starts: np.ndarray, valid: np.ndarray, episode_ends: np.ndarray, horizon: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(n, Ta) step index each chunk step reads (clamped to the episode's last step) and its mask."""
    starts = np.asarray(starts, np.int64)
    want = starts[:, None] + 1 + np.arange(horizon)[None, :]
    last = episode_last(episode_ends, starts)[:, None]
    idx = np.minimum(want, last)
    return idx, (want <= last) & np.asarray(valid, bool)[idx]


def sample_starts(valid: np.ndarray, episode_ends: np.ndarray, horizon: int,
                  episodes: list[int] | None = None) -> np.ndarray:
    """Valid steps with at least one real step in their chunk (of the given episodes; None: all)."""
    valid = np.asarray(valid, bool)
    steps = np.flatnonzero(valid)
    if episodes is not None:
        steps = steps[np.isin(np.searchsorted(episode_ends, steps, side="right"), episodes)]
    if not len(steps):
        return steps.astype(np.int64)
    # Any real step will do: a start whose next step is invalid may have real ones later in its chunk.
    # In blocks: the (n, Ta) index of a whole dataset at once is ~1 GB at a million steps.
    keep = np.zeros(len(steps), bool)
    for i in range(0, len(steps), STARTS_BLOCK):
        _, mask = chunk_targets(steps[i:i + STARTS_BLOCK], valid, episode_ends, horizon)
        keep[i:i + STARTS_BLOCK] = mask.any(axis=1)
    return steps[keep].astype(np.int64)


def _compose(poses: Poses, starts: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(n, Ta, S*(9+J)): the poses at `idx` in the frames of the poses at `starts`, then the joints."""
    Rt = np.swapaxes(poses.R[starts], -1, -2)  # (n, S, 3, 3): into the frame of the pose at t
    dp = np.einsum("nsij,nksj->nksi", Rt, poses.p[idx] - poses.p[starts][:, None])
    rel = rot6d(np.einsum("nsij,nksjl->nksil", Rt, poses.R[idx]))
    out = np.concatenate([dp, rel, poses.joints[idx]], axis=-1)
    return out.reshape(len(starts), idx.shape[1], -1).astype(np.float32)


def action_chunks(poses: Poses, starts: np.ndarray, valid: np.ndarray, episode_ends: np.ndarray,
                  horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, Ta, S*(9+J)) float32 chunks of relative actions and their (n, Ta) masks."""
    starts = np.asarray(starts, np.int64)
    idx, mask = chunk_targets(starts, valid, episode_ends, horizon)
    return _compose(poses, starts, idx), mask


def action_chunk(ee_pose: np.ndarray, hand_joints: np.ndarray, valid: np.ndarray, episode_ends: np.ndarray,
                 t: int, horizon: int, n_sides: int) -> tuple[np.ndarray, np.ndarray]:
    """One start's (Ta, S*(9+J)) chunk and (Ta,) mask, from the raw rows it needs only."""
    idx, mask = chunk_targets(np.array([t]), valid, episode_ends, horizon)
    rows = np.concatenate([[t], idx[0]])
    local = Poses(ee_pose[rows], hand_joints[rows], n_sides)
    return _compose(local, np.array([0]), np.arange(1, horizon + 1)[None, :])[0], mask[0]


def state_rows(state: np.ndarray, starts: np.ndarray, episode_ends: np.ndarray, rows: int) -> np.ndarray:
    """(n, rows, state_dim): `data/state` at t-rows+1 .. t; rows before the episode repeat its first.

    `data/state` already holds the H-step EE position history of each hand (H = the dataset's
    `history`: the paper's proprio horizon), so rows = 1 is the default."""
    starts = np.asarray(starts, np.int64)
    idx = starts[:, None] - np.arange(rows - 1, -1, -1)[None, :]
    idx = np.maximum(idx, episode_first(episode_ends, starts)[:, None])
    return np.asarray(state, np.float32)[idx]
