"""A stereo camera's two calibrations <-> the pair's extrinsics (ROS CameraInfo convention).

Each eye's CameraIntrinsics carries its rectification rotation R and rectified projection P. With
x_right = R_rl @ x_left + t_rl (metres, each eye's unrectified optical frame):

    rectified left  = R1 @ x_left;   rectified right = R2 @ x_right = rectified left + (Tx/fx', Ty/fy', 0)

where (Tx, Ty) = P2[:2, 3] (Tx = -fx' * baseline for a horizontal pair). So R_rl = R2^T R1 and
t_rl = R2^T (Tx/fx', Ty/fy', 0).
"""
from __future__ import annotations

import cv2
import numpy as np

from contract import topics
from contract.samples import CameraIntrinsics


class StereoError(ValueError):
    """The two calibrations do not describe a stereo pair."""


def extrinsics(left: CameraIntrinsics, right: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(R_rl, t_rl) with x_right = R_rl @ x_left + t_rl, from the two eyes' R and P."""
    if left.R is None or right.R is None or right.P is None:
        raise StereoError("a stereo pair needs R and P on both eyes' calibrations")
    R1 = np.asarray(left.R, np.float64).reshape(3, 3)
    R2 = np.asarray(right.R, np.float64).reshape(3, 3)
    P2 = np.asarray(right.P, np.float64).reshape(3, 4)
    if not (np.isfinite(R1).all() and np.isfinite(R2).all() and np.isfinite(P2).all()):
        raise StereoError("stereo calibration holds non-finite values")
    for name, R in (("left", R1), ("right", R2)):
        if abs(np.linalg.det(R) - 1.0) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
            raise StereoError(f"the {name} eye's R is not a rotation")
    if P2[0, 0] <= 0 or P2[1, 1] <= 0:
        raise StereoError("the right eye's P has no positive focal length")
    t_rect = np.array([P2[0, 3] / P2[0, 0], P2[1, 3] / P2[1, 1], 0.0])
    if np.linalg.norm(t_rect) <= 0:
        raise StereoError("the right eye's P gives a zero baseline (is it a mono calibration?)")
    return R2.T @ R1, R2.T @ t_rect


def baseline_m(left: CameraIntrinsics, right: CameraIntrinsics) -> float:
    return float(np.linalg.norm(extrinsics(left, right)[1]))


def stereo_calibrations(size: tuple[int, int], K1: np.ndarray, D1, K2: np.ndarray, D2, R: np.ndarray,
                        t: np.ndarray) -> tuple[CameraIntrinsics, CameraIntrinsics]:
    """Both eyes' calibration messages (frames TRACKING_FRAME and TRACKING_RIGHT_FRAME) for a pair of
    per-eye size (width, height), intrinsics K/D and extrinsics x_right = R @ x_left + t."""
    K1, K2 = (np.asarray(k, np.float64).reshape(3, 3) for k in (K1, K2))
    D1, D2 = (np.asarray(d, np.float64).ravel() for d in (D1, D2))
    R = np.asarray(R, np.float64).reshape(3, 3)
    t = np.asarray(t, np.float64).reshape(3, 1)
    R1, R2, P1, P2, *_ = cv2.stereoRectify(K1, D1, K2, D2, tuple(int(v) for v in size), R, t,
                                           flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    w, h = (int(v) for v in size)
    left = CameraIntrinsics(w, h, K1, tuple(float(v) for v in D1), topics.TRACKING_FRAME, R=R1, P=P1)
    right = CameraIntrinsics(w, h, K2, tuple(float(v) for v in D2), topics.TRACKING_RIGHT_FRAME, R=R2, P=P2)
    return left, right
