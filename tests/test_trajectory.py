"""Trajectory cleanup, alignment and representation on known signals."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from trainer.process.align import interp_poses, nearest_within, policy_times
from trainer.process.representation import build_action, build_state, matrices, relative_pose9, rot6d, rot6d_to_matrix
from trainer.process.trajectory import (
    clip_steps, continuous_quats, fill_gaps, gaussian_smooth, integrate_steps, percentile_bounds, relative_steps,
)

T = np.arange(100) * 16_666_667  # 60 Hz in ns


def _line_and_spin():
    s = T / 1e9
    p = np.stack([0.3 * s, 0.1 * np.ones_like(s), 0.8 - 0.2 * s], axis=1)
    q = Rotation.from_rotvec(np.outer(s, [0, 0, 1.5])).as_quat()  # 1.5 rad/s about z
    return p, q


def test_gaps_are_filled_linearly_and_by_slerp_and_ends_stay_unknown():
    p, q = _line_and_spin()
    valid = np.ones(100, bool)
    valid[20:35] = False
    valid[:5] = False
    valid[95:] = False
    pf, qf, known = fill_gaps(T, np.where(valid[:, None], p, 0), np.where(valid[:, None], q, [0, 0, 0, 1]), valid)
    assert not known[:5].any() and not known[95:].any() and known[5:95].all()
    np.testing.assert_allclose(pf[20:35], p[20:35], atol=1e-9)
    ang = (Rotation.from_quat(qf[20:35]).inv() * Rotation.from_quat(q[20:35])).magnitude()
    assert ang.max() < 1e-9


def test_smoothing_reduces_noise_and_keeps_unit_quaternions_across_sign_flips(rng):
    p, q = _line_and_spin()
    noisy_p = p + rng.normal(0, 0.003, p.shape)
    noisy_q = Rotation.from_quat(q) * Rotation.from_rotvec(rng.normal(0, 0.02, (100, 3)))
    qn = noisy_q.as_quat()
    qn[::2] *= -1  # the same rotations, alternate signs: a naive filter would average them to zero
    ps, qs = gaussian_smooth(noisy_p, qn, sigma=2.0)
    assert np.abs(np.linalg.norm(qs, axis=1) - 1).max() < 1e-12
    inner = slice(5, 95)
    assert np.abs(ps - p)[inner].mean() < 0.5 * np.abs(noisy_p - p)[inner].mean()
    err_s = (Rotation.from_quat(qs).inv() * Rotation.from_quat(q)).magnitude()[inner].mean()
    err_n = (noisy_q.inv() * Rotation.from_quat(q)).magnitude()[inner].mean()
    assert err_s < 0.6 * err_n
    assert (np.einsum("ij,ij->i", continuous_quats(qn)[1:], continuous_quats(qn)[:-1]) > 0).all()


def test_steps_round_trip_and_clipping_at_dataset_percentiles(rng):
    p, q = _line_and_spin()
    steps = relative_steps(p, q)
    p2, q2 = integrate_steps(p[0], q[0], steps)
    np.testing.assert_allclose(p2, p, atol=1e-9)
    spiky = steps.copy()
    spiky[50, 0] = 0.5  # a tracking glitch: 0.5 m in one step
    lo, hi = percentile_bounds([spiky, steps], 2, 97)
    clipped, n = clip_steps(spiky, (lo, hi))
    assert n >= 1 and clipped[50, 0] <= hi[0] < 0.01
    assert np.all(clipped >= lo - 1e-12) and np.all(clipped <= hi + 1e-12)


def test_alignment_nearest_within_tolerance_and_pose_interpolation():
    cams = np.array([0, 33, 66, 150, 166], dtype=np.int64) * 1_000_000
    steps = policy_times(0, 170_000_000, 30.0)
    idx, ok = nearest_within(cams, steps, tolerance_ns=10_000_000)
    assert list(ok) == [True, True, True, False, False, True]  # 100 and 133 ms have no frame within 10 ms
    assert idx[0] == 0 and idx[2] == 2 and idx[5] == 4
    p, q = _line_and_spin()
    t_dst = policy_times(int(T[0]), int(T[-1]), 30.0)
    pi, qi, inside = interp_poses(T, p, q, t_dst)
    assert inside.all()
    np.testing.assert_allclose(pi[:, 0], 0.3 * t_dst / 1e9, atol=1e-9)
    assert (Rotation.from_quat(qi).magnitude() - 1.5 * t_dst / 1e9 < 1e-9).all()


def test_representation_dimensions_and_values():
    R = Rotation.random(10, random_state=3).as_matrix()
    np.testing.assert_allclose(rot6d_to_matrix(rot6d(R)), R, atol=1e-12)
    p, q = _line_and_spin()
    Rm = matrices(q)
    P = p[:, None, :]
    J = np.zeros((100, 1, 17))
    action = build_action(P, Rm[:, None], J)
    assert action.shape == (100, 26)
    np.testing.assert_allclose(action[0, :9], relative_pose9(p[0], Rm[0], p[1], Rm[1]))
    np.testing.assert_allclose(action[-1, :9], relative_pose9(p[-1], Rm[-1], p[-1], Rm[-1]))  # stay
    assert build_state(P, Rm[:, None], 1).shape == (100, 3)
    P2 = np.stack([p, p + [0.3, 0, 0]], axis=1)
    R2 = np.stack([Rm, Rm], axis=1)
    assert build_action(P2, R2, np.zeros((100, 2, 17))).shape == (100, 52)
    state = build_state(P2, R2, 3)
    assert state.shape == (100, 27)
    np.testing.assert_allclose(state[50, -9:-6], Rm[50].T @ [0.3, 0, 0], atol=1e-12)  # right hand in the left's frame
