"""What the robot sends and gets back, in robot units, and the pose math between relative and absolute
targets (docs/TRAINING.md "Inference"). numpy only: the robot-side client imports this, not torch.

Poses are the dataset's (docs/FORMAT.md): per hand, position (m) + 6-D rotation (the first two rows of
R), hands in `sides` order (left before right), the robot's end effector in `robot_base`. A chunk's
step k is the pose at t+k+1 relative to the pose at t (position in t's EE frame, rotation R_tᵀ R_{t+k+1}),
so the absolute target is p_t + R_t dp and R_t R_rel.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from trainer.process.representation import relative_pose9, rot6d, rot6d_to_matrix


class ObservationError(ValueError):
    """An observation the policy cannot take; str() is one line naming the field."""


@dataclass
class Observation:
    """What the robot has at one control step."""

    images: dict[str, np.ndarray]  # camera name -> (H, W, 3) uint8 RGB, upright, at the camera's resolution
    ee_pose: np.ndarray  # (n, S*9) the last n EE poses at the policy rate, oldest first, the last = now
    timestamp: float  # seconds (the robot's clock) of the current step


@dataclass
class ActionChunk:
    """The policy's chunk in robot units: absolute targets, and the relative actions they came from."""

    timestamp: float  # of the observation
    timestamps: np.ndarray  # (Ta,) time each step is meant for: timestamp + (k+1) / hz
    ee_pose: np.ndarray  # (Ta, S*9) absolute EE targets in robot_base (position m + 6-D rotation)
    hand_joints: np.ndarray  # (Ta, S*J) hand joint targets (rad), in the dataset's `joint_names` order
    relative: np.ndarray  # (Ta, S*(9+J)) the actions w.r.t. the current pose (robot normalization undone)
    model_id: str
    inference_s: float = 0.0  # the policy's own time (preprocessing + network + postprocessing)
    ensembled: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (Ta,) chunks averaged per step

    @property
    def horizon(self) -> int:
        return len(self.timestamps)


def split_poses(ee_pose: np.ndarray, sides: int) -> tuple[np.ndarray, np.ndarray]:
    """(..., S*9) -> positions (..., S, 3) and rotation matrices (..., S, 3, 3)."""
    e = np.asarray(ee_pose, np.float64).reshape(*np.shape(ee_pose)[:-1], sides, 9)
    return e[..., :3], rot6d_to_matrix(e[..., 3:])


def join_poses(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Positions (..., S, 3) and rotations (..., S, 3, 3) -> (..., S*9)."""
    out = np.concatenate([p, rot6d(R)], axis=-1)
    return out.reshape(*out.shape[:-2], -1)


def absolute_targets(relative: np.ndarray, current: np.ndarray, sides: int) -> tuple[np.ndarray, np.ndarray]:
    """Relative actions (Ta, S*(9+J)) and the current pose (S*9,) -> absolute poses (Ta, S*9), joints (Ta, S*J).

    The rotations come back orthonormal (Gram-Schmidt of the predicted 6 numbers)."""
    rel = np.asarray(relative, np.float64).reshape(len(relative), sides, -1)
    p0, R0 = split_poses(current, sides)  # (S, 3), (S, 3, 3)
    p = p0[None] + np.einsum("sij,ksj->ksi", R0, rel[..., :3])
    R = np.einsum("sij,ksjl->ksil", R0, rot6d_to_matrix(rel[..., 3:9]))
    joints = rel[..., 9:].reshape(len(relative), -1)
    return join_poses(p, R), joints


def relative_actions(ee_pose: np.ndarray, hand_joints: np.ndarray, current: np.ndarray, sides: int) -> np.ndarray:
    """The inverse of absolute_targets: absolute poses (Ta, S*9) and joints (Ta, S*J) -> (Ta, S*(9+J))."""
    p, R = split_poses(ee_pose, sides)
    p0, R0 = split_poses(current, sides)
    rel = relative_pose9(p0[None], R0[None], p, R)  # (Ta, S, 9)
    joints = np.asarray(hand_joints, np.float64).reshape(len(ee_pose), sides, -1)
    return np.concatenate([rel, joints], axis=-1).reshape(len(ee_pose), -1)
