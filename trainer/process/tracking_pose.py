"""One frame's wrist pose from the refined corners of one cube's markers.

One PnP over all visible markers of the cube (SQPnP; IPPE with both solutions kept for a single
face), Levenberg-Marquardt refinement when enough faces are seen, a marker that misses the joint
pose dropped once; wrist = cube pose x WRIST_OFFSET_M.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from contract.wrist_cube import WRIST_OFFSET_M, WristCube
from trainer.process.tracking_camera import CameraModel
from trainer.process.tracking_config import NOT_DETECTED, POOR_FIT, TOO_FEW_MARKERS, TrackingConfig

_OFFSET = np.asarray(WRIST_OFFSET_M, np.float64)


@dataclass(frozen=True, eq=False)
class Observation:
    """One frame's wrist pose in the camera's sensor frame (a stereo camera: its left eye's):
    x_cam = R @ x_wrist + p.

    With a stereo camera n_markers and n_faces count over both eyes (a marker seen by both counts
    twice) and n_views says how many eyes the pose rests on."""

    R: np.ndarray  # (3, 3); the cube's orientation (the wrist frame keeps the cube's axes)
    p: np.ndarray  # (3,) metres
    n_markers: int  # markers of this cube detected
    n_faces: int  # faces in the final pose (outlier markers dropped)
    reprojection_px: float  # RMS corner reprojection error of the final pose
    # A single face's second IPPE solution (R, p, rms), when it fits almost as well: the pose is then
    # ambiguous in that frame alone and track_episode picks by continuity.
    alternative: tuple[np.ndarray, np.ndarray, float] | None = None
    n_views: int = 1  # eyes whose corners are in the pose (a mono camera: 1)

    @property
    def quat(self) -> np.ndarray:
        """Orientation as a unit quaternion (x, y, z, w)."""
        return Rotation.from_matrix(self.R).as_quat()

    @property
    def cube_t(self) -> np.ndarray:
        """The cube centre (camera frame), where the next frame's search starts."""
        return self.p - self.R @ _OFFSET


def angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    cos = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _errors(obj: np.ndarray, img: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Per-point reprojection error (n,) in pixels."""
    uv, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.D)
    return np.linalg.norm(uv.reshape(-1, 2) - img, axis=1)


def solve_pose(found: dict[int, np.ndarray], reliable: dict[int, bool], cube: WristCube, camera: CameraModel,
               config: TrackingConfig, last_R: np.ndarray | None) -> tuple[Observation | None, str | None]:
    """The wrist pose from one cube's markers (id -> corners (4, 2) in the sensor image), or None
    and the reason. reliable: whether each marker's corners refined; last_R: the cube's orientation
    in a recent frame (None if it has not been seen lately), to order a single face's solutions."""
    cfg, cam = config, camera
    if not found:
        return None, NOT_DETECTED
    n_markers = len(found)
    if n_markers < cfg.min_markers:
        return None, TOO_FEW_MARKERS
    # Markers whose corners did not refine are left out of the pose when others did; they still
    # tell a single face's two mirrored solutions apart.
    ids = [i for i in found if reliable.get(i, True)] or list(found)
    extra = [i for i in found if i not in ids]
    alternative = None
    for attempt in range(2):  # a second pass without the worst marker, if it is an outlier
        obj = cube.object_points(ids).astype(np.float64)
        img = np.concatenate([found[i] for i in ids])
        if len(ids) == 1:
            sols = _ippe(obj, img, cube, camera, config, extra, found, last_R)
            (rvec, tvec, _), alternative = sols[0], (sols[1] if len(sols) > 1 else None)
        else:
            ok, rvec, tvec = cv2.solvePnP(obj, img, cam.K, cam.D, flags=cv2.SOLVEPNP_SQPNP)
            if not ok:
                return None, POOR_FIT
            if len(ids) >= cfg.refine_min_faces:
                rvec, tvec = cv2.solvePnPRefineLM(obj, img, cam.K, cam.D, rvec, tvec)
            alternative = None
        per_point = _errors(obj, img, rvec, tvec, cam)
        per_marker = np.sqrt(np.mean(per_point.reshape(-1, 4) ** 2, axis=1))
        worst = int(np.argmax(per_marker))
        if attempt == 0 and len(ids) >= 2 and per_marker[worst] > cfg.marker_outlier_px:
            ids = [i for k, i in enumerate(ids) if k != worst]
            continue
        break
    rms = float(np.sqrt(np.mean(per_point**2)))
    if rms > cfg.max_reprojection_px:
        return None, POOR_FIT
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.ravel()
    if alternative is not None:
        rvec2, tvec2, err2 = alternative
        R2, _ = cv2.Rodrigues(rvec2)
        alternative = (R2, tvec2.ravel() + R2 @ _OFFSET, err2)
    return Observation(R, t + R @ _OFFSET, n_markers, len(ids), rms, alternative), None


def _ippe(obj: np.ndarray, img: np.ndarray, cube: WristCube, cam: CameraModel, cfg: TrackingConfig,
          extra: list[int], found: dict[int, np.ndarray], last_R: np.ndarray | None
          ) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """A single face's solutions, the likelier first; the second only if it is still plausible
    (a face seen nearly head-on fits two mirrored tilts about equally well). Other markers of
    the cube, even with rough corners, decide between them; else the one nearer the last pose
    seen (if recent) goes first, else the better-fitting one."""
    n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, cam.K, cam.D, flags=cv2.SOLVEPNP_IPPE)
    sols = sorted(((rvecs[k], tvecs[k], float(np.ravel(errs)[k])) for k in range(n)), key=lambda s: s[2])
    floor = max(sols[0][2], cfg.ambiguity_min_error_px)
    sols = [s for s in sols if s[2] <= cfg.ambiguity_ratio * floor]
    if len(sols) > 1 and extra:
        obj2 = cube.object_points(extra).astype(np.float64)
        img2 = np.concatenate([found[i] for i in extra])
        votes = [float(np.sqrt(np.mean(_errors(obj2, img2, r, t, cam) ** 2))) for r, t, _ in sols]
        order = np.argsort(votes)
        if votes[order[0]] < cfg.ambiguity_vote_ratio * votes[order[1]]:
            return [sols[order[0]]]
    if len(sols) > 1 and last_R is not None:
        sols.sort(key=lambda s: angle_deg(cv2.Rodrigues(s[0])[0], last_R))
    return sols
