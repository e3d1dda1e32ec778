"""Alignment of every stream at the policy rate.

Images: the nearest frame within a tolerance; a step without one is invalid (never a silently
duplicated frame). Poses: linear position + SLERP; joints: linear. Outside a stream's time range
nothing is extrapolated: those steps are invalid.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def policy_times(t_start_ns: int, t_end_ns: int, hz: float) -> np.ndarray:
    step = int(round(1e9 / hz))
    return np.arange(t_start_ns, t_end_ns + 1, step, dtype=np.int64)


def inside(t_src: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    if len(t_src) == 0:
        return np.zeros(len(t_dst), bool)
    return (t_dst >= t_src[0]) & (t_dst <= t_src[-1])


def interp_linear(t_src: np.ndarray, x: np.ndarray, t_dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, D) values at t_dst and the mask of steps inside the source range."""
    ok = inside(t_src, t_dst)
    x = np.asarray(x, float).reshape(len(t_src), -1)
    out = np.empty((len(t_dst), x.shape[1]))
    if len(t_src) == 0:
        out[:] = np.nan
        return out, ok
    ts, td = t_src.astype(float), t_dst.astype(float)
    for k in range(x.shape[1]):
        out[:, k] = np.interp(td, ts, x[:, k])
    out[~ok] = np.nan
    return out, ok


def interp_poses(t_src: np.ndarray, p: np.ndarray, quat: np.ndarray, t_dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (linear) and orientations (SLERP) at t_dst; mask of steps inside the source range."""
    pos, ok = interp_linear(t_src, p, t_dst)
    q = np.full((len(t_dst), 4), np.nan)
    if len(t_src) >= 2 and ok.any():
        q[ok] = Slerp(t_src.astype(float), Rotation.from_quat(quat))(t_dst[ok].astype(float)).as_quat()
    elif len(t_src) == 1:
        q[ok] = quat[0]
    return pos, q, ok


def nearest_within(t_src: np.ndarray, t_dst: np.ndarray, tolerance_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest source sample for each step, and whether it is within the tolerance."""
    if len(t_src) == 0:
        return np.zeros(len(t_dst), int), np.zeros(len(t_dst), bool)
    j = np.clip(np.searchsorted(t_src, t_dst), 1, len(t_src) - 1) if len(t_src) > 1 else np.zeros(len(t_dst), int)
    if len(t_src) > 1:
        left_closer = np.abs(t_dst - t_src[j - 1]) <= np.abs(t_src[j] - t_dst)
        j = np.where(left_closer, j - 1, j)
    return j, np.abs(t_src[j] - t_dst) <= tolerance_ns
