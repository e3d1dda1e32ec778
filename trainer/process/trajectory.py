"""Wrist-trajectory cleanup: fill tracking gaps, clip outlier steps, smooth.

Rotations are handled with scipy's Rotation/Slerp (quaternions x, y, z, w).
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation, Slerp


def fill_gaps(t: np.ndarray, p: np.ndarray, quat: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Interior gaps: linear position, SLERP rotation between the valid neighbours.

    Returns (p, quat, known): `known` is False before the first and after the last valid sample,
    where nothing can be interpolated (those samples are left as they were and must not be used).
    """
    valid = np.asarray(valid, bool)
    p, quat = np.array(p, float, copy=True), np.array(quat, float, copy=True)
    known = np.zeros(len(t), bool)
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return p, quat, known
    known[idx[0] : idx[-1] + 1] = True
    gaps = known & ~valid
    if gaps.any():
        tv = t[idx].astype(float)
        tg = t[gaps].astype(float)
        for k in range(3):
            p[gaps, k] = np.interp(tg, tv, p[idx, k])
        if len(idx) >= 2:
            quat[gaps] = Slerp(tv, Rotation.from_quat(quat[idx]))(tg).as_quat()
        else:
            quat[gaps] = quat[idx[0]]
    return p, quat, known


def continuous_quats(quat: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive quaternions lie in the same hemisphere (q and -q are one rotation)."""
    q = np.array(quat, float, copy=True)
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    return q


def gaussian_smooth(p: np.ndarray, quat: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian smoothing along time (sigma in samples); quaternions smoothed then renormalized."""
    if sigma <= 0 or len(p) < 2:
        return np.array(p, float), np.array(quat, float)
    ps = gaussian_filter1d(np.asarray(p, float), sigma, axis=0, mode="nearest")
    qs = gaussian_filter1d(continuous_quats(quat), sigma, axis=0, mode="nearest")
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    return ps, qs


def relative_steps(p: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """(N-1, 6): each step's motion in the frame of its start: position delta and rotation vector."""
    R = Rotation.from_quat(quat)
    inv = R[:-1].inv()
    dp = inv.apply(p[1:] - p[:-1])
    dr = (inv * R[1:]).as_rotvec()
    return np.hstack([dp, dr])


def integrate_steps(p0: np.ndarray, q0: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of relative_steps: the trajectory from its first pose and its steps."""
    n = len(steps) + 1
    p = np.empty((n, 3))
    q = np.empty((n, 4))
    p[0], q[0] = p0, q0
    R = Rotation.from_quat(q0)
    for i, s in enumerate(steps, start=1):
        p[i] = p[i - 1] + R.apply(s[:3])
        R = R * Rotation.from_rotvec(s[3:])
        q[i] = R.as_quat()
    return p, q


def percentile_bounds(steps: list[np.ndarray], lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension percentiles of the steps of a whole dataset."""
    allsteps = np.vstack([s for s in steps if len(s)]) if any(len(s) for s in steps) else np.zeros((0, 6))
    if not len(allsteps):
        return np.full(6, -np.inf), np.full(6, np.inf)
    return np.percentile(allsteps, lo, axis=0), np.percentile(allsteps, hi, axis=0)


def clip_steps(steps: np.ndarray, bounds: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, int]:
    """Clip each dimension into [lo, hi]; returns the clipped steps and how many values moved."""
    clipped = np.clip(steps, bounds[0], bounds[1])
    return clipped, int(np.count_nonzero(clipped != steps))
