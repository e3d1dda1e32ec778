"""Temporal ensembling of overlapping action chunks (ACT, Zhao et al. 2023, "temporal ensemble").

A new chunk is served with each of its steps replaced by the weighted mean of every kept chunk's
prediction for the same instant: chunk j's step k is meant for t_j + (k+1)/hz, and two steps match
when they are meant for the same control tick (their times round to the same period). Weights are
ACT's: w_i = exp(-m * i) over the chunks that predict that instant, i = 0 the oldest, so a larger m
lets new observations in faster. Averaged in absolute targets (the chunks' relative actions are
relative to different poses), rotations as the mean 6-D vector made orthonormal again; the relative
actions are then recomputed w.r.t. the newest chunk's current pose. A timestamp that does not move
forward (a new episode, a restarted controller) starts afresh.
"""
from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass

import numpy as np

from trainer.infer.chunk import ActionChunk, join_poses, relative_actions, split_poses
from trainer.process.representation import rot6d_to_matrix
from yamlconfig import ConfigValueError


@dataclass
class EnsembleConfig:
    chunks: int = 0  # K: the newest K chunks are averaged (0 or 1: off, each chunk served as predicted)
    coefficient: float = 0.01  # m in w_i = exp(-m i) (ACT's default)

    def __post_init__(self) -> None:
        if not 0 <= self.chunks <= 1024:
            raise ConfigValueError("chunks", f"must be between 0 and 1024, got {self.chunks!r}")
        if not (np.isfinite(self.coefficient) and self.coefficient >= 0):
            raise ConfigValueError("coefficient", f"must be a finite number >= 0, got {self.coefficient!r}")

    @property
    def enabled(self) -> bool:
        return self.chunks > 1


def weights(n: int, coefficient: float) -> np.ndarray:
    """ACT's weights of n predictions of one instant, oldest first, summing to 1."""
    w = np.exp(-coefficient * np.arange(n))
    return w / w.sum()


class TemporalEnsembler:
    """Keeps the last K chunks of one robot (one connection) and ensembles each new one with them."""

    def __init__(self, config: EnsembleConfig, hz: float, sides: int) -> None:
        self.config, self.hz, self.sides = config, hz, sides
        self.chunks: deque[ActionChunk] = deque(maxlen=max(1, config.chunks))

    def reset(self) -> None:
        self.chunks.clear()

    def add(self, chunk: ActionChunk, current_pose: np.ndarray) -> ActionChunk:
        """`chunk` ensembled with the kept ones (then kept itself); `current_pose` (S*9,) is its observation's."""
        if not self.config.enabled:
            return chunk
        if self.chunks and chunk.timestamp <= self.chunks[-1].timestamp:
            self.reset()
        self.chunks.append(chunk)
        ticks = np.rint(chunk.timestamps * self.hz).astype(np.int64)
        n = len(ticks)
        preds_p: list[list[np.ndarray]] = [[] for _ in range(n)]
        preds_r: list[list[np.ndarray]] = [[] for _ in range(n)]
        preds_j: list[list[np.ndarray]] = [[] for _ in range(n)]
        for old in self.chunks:  # oldest first
            index = {int(tick): k for k, tick in enumerate(np.rint(old.timestamps * self.hz).astype(np.int64))}
            p, R = split_poses(old.ee_pose, self.sides)
            for k, tick in enumerate(ticks):
                i = index.get(int(tick))
                if i is not None:
                    preds_p[k].append(p[i])
                    preds_r[k].append(R[i][..., :2, :].reshape(self.sides, 6))
                    preds_j[k].append(old.hand_joints[i])
        pos, rot6, joints = [], [], []
        for k in range(n):
            w = weights(len(preds_p[k]), self.config.coefficient)
            pos.append(np.tensordot(w, np.stack(preds_p[k]), axes=1))
            rot6.append(np.tensordot(w, np.stack(preds_r[k]), axes=1))
            joints.append(np.tensordot(w, np.stack(preds_j[k]), axes=1))
        R = rot6d_to_matrix(np.stack(rot6))  # the averaged (Ta, S, 6), made orthonormal again
        ee_pose = join_poses(np.stack(pos), R)
        hand_joints = np.stack(joints)
        return dataclasses.replace(chunk, ee_pose=ee_pose, hand_joints=hand_joints,
                                   relative=relative_actions(ee_pose, hand_joints, current_pose, self.sides),
                                   ensembled=np.array([len(x) for x in preds_p], np.int64))
