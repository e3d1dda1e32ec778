"""Wrist tracking over both eyes of a side-by-side stereo camera (tracking_camera.StereoCameraModel).

Per frame: the frame is cut into its left and right halves; each eye has its own MarkerFinder,
searching around where the cube is predicted (the left eye's prediction moved into the right eye by
the extrinsics) or, for a lost cube, its whole half; corners are refined per eye as for a mono
camera. Then one pose over both views: each eye's mono solution (tracking_pose.solve_pose, taken
into the left eye's frame) starts a Levenberg-Marquardt fit of the joint reprojection error of every
refined corner in both eyes; the marker (in one eye) that misses that pose worst is dropped once,
and the max_reprojection_px gate applies as for mono. A cube seen by one eye only keeps that eye's
mono solution (in the left eye's frame), and so does the better eye's when the joint fit misses the
gate (the views disagree: a misread marker, a stale calibration). One face seen by both eyes can
still fit two mirrored tilts: both are fitted jointly, and the second is kept as the Observation's
alternative for track_episode's continuity pass, as for one eye. Poses are in the left eye's
unrectified frame.

Why both views: one eye tells a marker's depth only from its apparent size (6.4 cm at 1.5 m is
~30 px at fx 700, so a pixel of size error is 5 cm of depth); the second eye adds the disparity,
which for a 63 mm baseline is about as large (~29 px at 1.5 m) and so about as informative, and
independent; and its corners are a second, independent set for the orientation, whose error the
10 cm from cube to wrist turns into position error. Measured (benchmarks/bench_stereo_tracking.py,
docs/ALGORITHMS.md): at 1.0-1.5 m 0.6-0.8x the left eye's median position error alone, 0.4-0.7x
its p95.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from contract.wrist_cube import WRIST_OFFSET_M, WristCube
from trainer.process.tracking_camera import StereoCameraModel
from trainer.process.tracking_config import NOT_DETECTED, POOR_FIT, TOO_FEW_MARKERS, TrackingConfig
from trainer.process.tracking_pose import Observation, angle_deg, solve_pose
from trainer.process.tracking_search import MarkerFinder, Prediction

_OFFSET = np.asarray(WRIST_OFFSET_M, np.float64)
_ZERO3 = np.zeros(3)
# Two joint solutions closer than this are one (the LM from both eyes' starts meets in one minimum).
_SAME_DEG, _SAME_M = 0.5, 1e-3
_LM_ITERATIONS = 30  # from a mono start the fit converges in 3-6; the rest is headroom
_LM_STOP = 1e-10  # squared step (radians, metres) below which the fit has converged

EyeMarkers = tuple[dict[int, np.ndarray], dict[int, bool]]  # MarkerFinder.find's (corners, reliable)


class StereoMarkerFinder:
    """A MarkerFinder per eye over the two halves of a side-by-side frame."""

    def __init__(self, camera: StereoCameraModel, cubes: dict[str, WristCube], config: TrackingConfig) -> None:
        self.camera = camera
        self.eyes = (MarkerFinder(camera.left, cubes, config), MarkerFinder(camera.right, cubes, config))
        self.side_of = self.eyes[0].side_of

    def find(self, image: np.ndarray, predictions: dict[str, Prediction], search_all: bool
             ) -> tuple[EyeMarkers, EyeMarkers]:
        """Each eye's markers (corners in that eye's own pixels) in a full-size side-by-side frame."""
        w = self.camera.left.width
        halves = (image[:, :w], image[:, w:])  # views, not copies: OpenCV takes the row stride
        preds = (predictions, {s: right_prediction(p, self.camera) for s, p in predictions.items()})
        found = tuple(f.find(img, 1.0, pr, search_all) for f, img, pr in zip(self.eyes, halves, preds))
        return found[0], found[1]


def right_prediction(pred: Prediction, camera: StereoCameraModel) -> Prediction:
    """A prediction in the left eye's frame, moved into the right eye's."""
    R, t = camera.to_right(pred.R, pred.t)
    return Prediction(R, t, camera.to_right(pred.R, pred.t_next)[1])


def for_side(markers: EyeMarkers, side_of: dict[int, str], side: str) -> EyeMarkers:
    """One eye's markers of one hand's cube."""
    found, reliable = markers
    ids = [i for i in found if side_of[i] == side]
    return {i: found[i] for i in ids}, {i: reliable[i] for i in ids}


@dataclass(frozen=True, eq=False)
class _Group:
    """The four corners of one marker in one eye."""

    eye: int  # 0 left, 1 right
    marker: int
    obj: np.ndarray  # (4, 3) cube frame
    img: np.ndarray  # (4, 2) that eye's pixels


@dataclass(frozen=True, eq=False)
class _Fit:
    R: np.ndarray  # cube -> left eye
    t: np.ndarray  # cube centre in the left eye's frame
    errors: np.ndarray  # (n groups, 4) corner reprojection errors, pixels

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.errors**2)))


def _groups(markers: EyeMarkers, eye: int, cube: WristCube) -> tuple[list[_Group], list[_Group]]:
    """An eye's markers for the pose (those whose corners refined, or all if none did, as for mono)
    and the others (rough corners: they only vote between a single face's two solutions)."""
    found, reliable = markers
    ids = [i for i in found if reliable.get(i, True)] or list(found)
    make = lambda i: _Group(eye, i, cube.object_points([i]).astype(np.float64), np.asarray(found[i], np.float64))
    return [make(i) for i in ids], [make(i) for i in found if i not in ids]


def _project(camera: StereoCameraModel, eye: int, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Left-eye-frame points (n, 3) -> that eye's pixels (n, 2), distortion included, and their
    derivative by the left-frame point (n, 2, 3)."""
    cam = camera.left
    if eye == 1:
        cam, X = camera.right, X @ camera.R_rl.T + camera.t_rl
    # With a zero pose, d(pixel)/d(tvec) is d(pixel)/d(point): the projection's own Jacobian.
    uv, jac = cv2.projectPoints(X, _ZERO3, _ZERO3, cam.K, cam.D)
    J = jac[:, 3:6].reshape(-1, 2, 3)
    return uv.reshape(-1, 2), (J @ camera.R_rl if eye == 1 else J)


def _residuals(groups: list[_Group], camera: StereoCameraModel, R: np.ndarray, t: np.ndarray,
               jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Corner residuals (4 n groups, 2) and, if asked, their Jacobian (4 n, 2, 6) by a rotation
    about the cube centre (left-multiplied) and a translation, both in the left eye's frame.
    groups: the left eye's first (one projection per eye)."""
    res, jac = [], []
    for eye in (0, 1):
        gs = [g for g in groups if g.eye == eye]
        if not gs:
            continue
        rot = np.concatenate([g.obj for g in gs]) @ R.T
        uv, J = _project(camera, eye, rot + t)
        res.append(uv - np.concatenate([g.img for g in gs]))
        if jacobian:
            skew = np.zeros((len(rot), 3, 3))  # d(exp([w]) R x + t)/dw = -[R x]x; d/dt = I
            skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -rot[:, 2], rot[:, 1], -rot[:, 0]
            skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = rot[:, 2], -rot[:, 1], rot[:, 0]
            jac.append(np.concatenate([J @ -skew, J], axis=2))
    return np.concatenate(res), (np.concatenate(jac) if jacobian else None)


def _fit(groups: list[_Group], camera: StereoCameraModel, R: np.ndarray, t: np.ndarray) -> _Fit:
    """Levenberg-Marquardt on the joint reprojection error of the groups' corners from (R, t)."""
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    r, J = _residuals(groups, camera, R, t, True)
    cost, lam = float(np.sum(r**2)), 1e-3
    for _ in range(_LM_ITERATIONS):
        Jm, rv = J.reshape(-1, 6), r.reshape(-1)
        H, g = Jm.T @ Jm, Jm.T @ rv
        try:
            step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
        except np.linalg.LinAlgError:
            break
        R_new = cv2.Rodrigues(step[:3])[0] @ R
        t_new = t + step[3:]
        r_new, J_new = _residuals(groups, camera, R_new, t_new, True)
        cost_new = float(np.sum(r_new**2))
        if cost_new < cost:
            R, t, r, J, cost, lam = R_new, t_new, r_new, J_new, cost_new, lam * 0.1
            if float(step @ step) < _LM_STOP:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    errors = np.linalg.norm(r, axis=1).reshape(len(groups), 4)
    return _Fit(R, t, errors)


def _distinct(fits: list[_Fit]) -> list[_Fit]:
    """The fits, best first, without repeats of a pose already kept."""
    kept: list[_Fit] = []
    for f in sorted(fits, key=lambda f: f.rms):
        if all(angle_deg(f.R, k.R) > _SAME_DEG or np.linalg.norm(f.t - k.t) > _SAME_M for k in kept):
            kept.append(f)
    return kept


def _in_left(obs: Observation | None, camera: StereoCameraModel) -> Observation | None:
    """A right-eye mono observation in the left eye's frame."""
    if obs is None:
        return None
    R, p = camera.to_left(obs.R, obs.p)
    alt = None
    if obs.alternative is not None:
        R2, p2 = camera.to_left(obs.alternative[0], obs.alternative[1])
        alt = (R2, p2, obs.alternative[2])
    return Observation(R, p, obs.n_markers, obs.n_faces, obs.reprojection_px, alt, 1)


def _starts(*views: Observation | None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Cube poses (R, centre) to start the joint fit from: each eye's mono pose and a single face's
    other solution, the better-supported view (more faces, then the lower error) first."""
    out = []
    for o in sorted((o for o in views if o is not None), key=lambda o: (-o.n_faces, o.reprojection_px)):
        out.append((o.R, o.cube_t))
        if o.alternative is not None:
            R2, p2, _ = o.alternative
            out.append((R2, p2 - R2 @ _OFFSET))
    return out


def solve_stereo_pose(views: tuple[EyeMarkers, EyeMarkers], cube: WristCube, camera: StereoCameraModel,
                      config: TrackingConfig, last_R: np.ndarray | None) -> tuple[Observation | None, str | None]:
    """The wrist pose (left eye's frame) from one cube's markers in both eyes, or None and the reason.
    views: (left, right) as MarkerFinder.find gives them, for this cube only; last_R: the cube's
    orientation in a recent frame (left eye's frame), to order a single face's solutions."""
    cfg = config
    (found_l, _), (found_r, _) = views
    if not found_l and not found_r:
        return None, NOT_DETECTED
    if len(set(found_l) | set(found_r)) < cfg.min_markers:
        return None, TOO_FEW_MARKERS
    mono_l, why_l = solve_pose(*views[0], cube, camera.left, cfg, last_R) if found_l else (None, NOT_DETECTED)
    last_R_right = None if last_R is None else camera.R_rl @ last_R
    mono_r, why_r = solve_pose(*views[1], cube, camera.right, cfg, last_R_right) if found_r else (None, NOT_DETECTED)
    mono_r = _in_left(mono_r, camera)
    if not found_r:
        return mono_l, why_l
    if not found_l:
        return mono_r, why_r
    starts = _starts(mono_l, mono_r)
    if not starts:  # neither eye alone gives a pose that fits: nothing sound to start from
        return None, why_l or why_r
    used_l, extra_l = _groups(views[0], 0, cube)
    used_r, extra_r = _groups(views[1], 1, cube)
    groups, extra = used_l + used_r, extra_l + extra_r
    for attempt in range(2):  # a second pass without the worst marker (in one eye), if it is an outlier
        fits = _distinct([_fit(groups, camera, R, t) for R, t in starts])
        best = fits[0]
        per_group = np.sqrt(np.mean(best.errors**2, axis=1))
        worst = int(np.argmax(per_group))
        if attempt == 0 and len(groups) >= 2 and per_group[worst] > cfg.marker_outlier_px:
            groups = [g for k, g in enumerate(groups) if k != worst]
            continue
        break
    if best.rms > cfg.max_reprojection_px:
        # The views disagree (a misread marker, or a stale calibration): the better eye alone, if it fits.
        fallback = [o for o in (mono_l, mono_r) if o is not None]
        if not fallback:
            return None, POOR_FIT
        return min(fallback, key=lambda o: (-o.n_faces, o.reprojection_px)), None
    best, alternative = _order_single_face(fits, groups, extra, camera, cfg, last_R)
    n_markers = len(found_l) + len(found_r)
    n_views = len({g.eye for g in groups})
    return Observation(best.R, best.t + best.R @ _OFFSET, n_markers, len(groups), best.rms, alternative, n_views), None


def _order_single_face(fits: list[_Fit], groups: list[_Group], extra: list[_Group], camera: StereoCameraModel,
                       cfg: TrackingConfig, last_R: np.ndarray | None
                       ) -> tuple[_Fit, tuple[np.ndarray, np.ndarray, float] | None]:
    """The pose and, when one face alone fits two mirrored tilts about equally well (in both eyes),
    the other one for track_episode's continuity pass, ordered as tracking_pose does for one eye:
    by the rough markers' votes, else nearer the last pose, else the better fit."""
    best = fits[0]
    if len({g.marker for g in groups}) > 1 or len(fits) < 2:
        return best, None
    floor = max(best.rms, cfg.ambiguity_min_error_px)
    pair = [f for f in fits[:2] if f.rms <= cfg.ambiguity_ratio * floor]
    if len(pair) < 2:
        return best, None
    if extra:
        votes = [float(np.sqrt(np.mean(_residuals(extra, camera, f.R, f.t, False)[0] ** 2))) for f in pair]
        order = np.argsort(votes)
        if votes[order[0]] < cfg.ambiguity_vote_ratio * votes[order[1]]:
            return pair[order[0]], None
    if last_R is not None:
        pair.sort(key=lambda f: angle_deg(f.R, last_R))
    first, second = pair
    return first, (second.R, second.t + second.R @ _OFFSET, second.rms)
