"""Wrist poses over an episode's frames: a single face's two-fold ambiguity resolved by continuity,
implausible jumps rejected."""
from __future__ import annotations

import dataclasses

import numpy as np

from trainer.process.tracking_config import TrackingConfig
from trainer.process.tracking_pose import Observation, angle_deg


def resolve_ambiguity(t_ns: np.ndarray, obs: list[Observation | None],
                      config: TrackingConfig | None = None) -> list[Observation | None]:
    """Pick each ambiguous frame's pose by continuity: a Viterbi pass over the candidates (the pose,
    plus a single face's second solution), cost = rotation change + position change between
    consecutive observed frames (weaker across long gaps) + reprojection error."""
    cfg = config or TrackingConfig()
    idx = [k for k, o in enumerate(obs) if o is not None]
    if not any(obs[k].alternative is not None for k in idx):
        return obs
    cands: list[list[tuple[np.ndarray, np.ndarray, float]]] = []
    for k in idx:
        o = obs[k]
        c = [(o.R, o.p, o.reprojection_px)]
        if o.alternative is not None:
            c.append(o.alternative)
        cands.append(c)
    cost = [np.array([c[2] for c in cands[0]])]
    back: list[np.ndarray] = []
    for j in range(1, len(idx)):
        dt = (t_ns[idx[j]] - t_ns[idx[j - 1]]) / 1e9
        weight = 1.0 / (1.0 + dt / cfg.continuity_gap_s)
        prev, cur = cands[j - 1], cands[j]
        trans = np.array([[weight * (angle_deg(a[0], b[0]) + cfg.continuity_deg_per_m * np.linalg.norm(a[1] - b[1]))
                           for a in prev] for b in cur])  # (cur, prev)
        total = trans + cost[-1][None, :]
        back.append(np.argmin(total, axis=1))
        cost.append(total.min(axis=1) + np.array([c[2] for c in cur]))
    choice = [int(np.argmin(cost[-1]))]
    for b in reversed(back):
        choice.append(int(b[choice[-1]]))
    choice.reverse()
    out = list(obs)
    for j, k in enumerate(idx):
        if choice[j] == 1:
            o = obs[k]
            R, p, rms = o.alternative
            out[k] = dataclasses.replace(o, R=R, p=p, reprojection_px=rms, alternative=(o.R, o.p, o.reprojection_px))
    return out


def reject_jumps(
    t_ns: np.ndarray, p: np.ndarray, R: np.ndarray, valid: np.ndarray, config: TrackingConfig
) -> np.ndarray:
    """Frames to reject (bool, N): short runs separated from their neighbours by implausible motion.

    Consecutive valid poses are linked when the speed and angular speed between them are within the
    limits; runs of linked frames are cut at the other links. The shortest run next to a cut (of at
    most max_jump_run frames) is rejected and its neighbours are compared afresh, until no cut is
    left or every run beside one is longer than max_jump_run (then both sides are kept: a real fast
    motion or a long, consistent stretch is not a glitch).
    """
    idx = np.flatnonzero(valid)
    rejected = np.zeros(len(valid), bool)
    if len(idx) < 2:
        return rejected

    def plausible(i: int, j: int) -> bool:
        dt = max((t_ns[j] - t_ns[i]) / 1e9, 1e-6)
        speed = np.linalg.norm(p[j] - p[i]) / dt
        return speed <= config.max_speed_m_s and angle_deg(R[i], R[j]) / dt <= config.max_angular_speed_deg_s

    runs: list[list[int]] = [[int(idx[0])]]
    for i, j in zip(idx[:-1], idx[1:]):
        if plausible(int(i), int(j)):
            runs[-1].append(int(j))
        else:
            runs.append([int(j)])
    cut = [False] + [True] * (len(runs) - 1)  # cut[k]: between runs k-1 and k
    while len(runs) > 1:
        beside = [k for k in range(len(runs)) if (cut[k] or (k + 1 < len(runs) and cut[k + 1]))
                  and len(runs[k]) <= config.max_jump_run]
        if not beside:
            break
        k = min(beside, key=lambda k: len(runs[k]))
        rejected[runs[k]] = True
        del runs[k], cut[k]
        if 0 < k < len(runs):  # the run before and the run after the removed one now meet
            if plausible(runs[k - 1][-1], runs[k][0]):
                runs[k - 1].extend(runs.pop(k))
                del cut[k]
            else:
                cut[k] = True
        elif k == 0 and runs:
            cut[0] = False
    return rejected
