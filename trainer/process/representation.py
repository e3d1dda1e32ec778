"""The policy's state and action layout (DexWild appendix), from aligned poses and joints.

Per hand: EE pose = position (3) + 6-D rotation (the first two rows of R). Action per step =
the next step's EE pose relative to the current one (9) + the next hand joint targets (J): 26-D for
one hand with LEAP V2 (17 joints), 52-D bimanual. State = the EE position history, each past
position expressed in the current EE frame (3 per step of history), both hands' histories plus the
inter-hand pose (right relative to left, 9) when bimanual: 3-D single-hand (history 1), 27-D bimanual
(history 3). Training samplers build action chunks of any length from the stored absolute poses.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def rot6d(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two rows of R."""
    R = np.asarray(R, float)
    return R[..., :2, :].reshape(*R.shape[:-2], 6)


def rot6d_to_matrix(r6: np.ndarray) -> np.ndarray:
    """Back to a rotation matrix by Gram-Schmidt (robust to small errors in the 6 numbers)."""
    r6 = np.asarray(r6, float)
    a, b = r6[..., :3], r6[..., 3:]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-2)


def relative_pose9(p_from: np.ndarray, R_from: np.ndarray, p_to: np.ndarray, R_to: np.ndarray) -> np.ndarray:
    """Pose `to` in the frame of pose `from`: (..., 9) = position (3) + 6-D rotation."""
    Rt = np.swapaxes(R_from, -1, -2)
    dp = np.einsum("...ij,...j->...i", Rt, p_to - p_from)
    return np.concatenate([dp, rot6d(Rt @ R_to)], axis=-1)


def matrices(quat: np.ndarray) -> np.ndarray:
    q = np.asarray(quat, float)
    return Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(*q.shape[:-1], 3, 3)


def build_action(p: np.ndarray, R: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """(T, S, 3), (T, S, 3, 3), (T, S, J) -> (T, S*(9+J)); the last step's action is 'stay'."""
    nxt = np.concatenate([np.arange(1, len(p)), [len(p) - 1]])
    rel = relative_pose9(p, R, p[nxt], R[nxt])
    return np.concatenate([rel, joints[nxt]], axis=-1).reshape(len(p), -1)


def build_state(p: np.ndarray, R: np.ndarray, horizon: int) -> np.ndarray:
    """(T, S, 3), (T, S, 3, 3) -> (T, S*3*horizon (+9 if S == 2)). Steps before the start repeat it."""
    T, S = p.shape[:2]
    Rt = np.swapaxes(R, -1, -2)
    parts = []
    for k in range(1, horizon + 1):
        prev = p[np.maximum(np.arange(T) - k, 0)]
        parts.append(np.einsum("tsij,tsj->tsi", Rt, prev - p))
    hist = np.stack(parts, axis=2).reshape(T, S * 3 * horizon)
    if S == 2:  # sides are sorted: index 0 is left, 1 is right
        inter = relative_pose9(p[:, 0], R[:, 0], p[:, 1], R[:, 1])
        hist = np.concatenate([hist, inter], axis=1)
    return hist
