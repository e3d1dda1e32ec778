"""Wrist tracking: the wrist cube's ArUco markers in the tracking-camera frames -> wrist poses.

Per frame: decode (grayscale), find the markers (near where each cube was last seen, or a
downscaled whole-frame search for a lost cube), refine every marker's corners to sub-pixel by
fitting lines to its four outer edges, then one PnP over all visible markers of a cube (SQPnP;
IPPE with both solutions kept for a single face), Levenberg-Marquardt refinement when enough faces
are seen, wrist = cube pose x WRIST_OFFSET_M. Poses are in the camera's unrotated sensor frame (the
frame of /tracking/calibration and of the simulated ground truth), whatever the camera's mounting.

Per episode (`track_episode`): a single face's two-fold pose ambiguity is resolved by continuity
(Viterbi over the whole sequence), then short runs that jump implausibly (speed or angular speed
above the limits) are marked invalid. Invalid frames hold NaN, never a held or sentinel pose.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from devices.samples import CameraIntrinsics
from recorder.format import topics as T
from recorder.format.hardware import WRIST_OFFSET_M, WristCube, wrist_cube
from recorder.format.reader import EpisodeReader

# Why a frame has no valid pose (WristTrack.reasons keys).
NOT_DETECTED = "not detected"
TOO_FEW_MARKERS = "too few markers"
POOR_FIT = "poor fit"
JUMP_REJECTED = "jump rejected"
BAD_FRAME = "undecodable frame"

_CELLS = 8  # a 6x6 marker plus its one-cell black border, in cells across


class TrackingError(ValueError):
    """The episode cannot be tracked at all (no calibration, frames not matching it)."""


@dataclass(kw_only=True)
class TrackingConfig:
    # Plausibility between consecutive valid poses (wrist motion): faster is a jump.
    max_speed_m_s: float = 3.0
    max_angular_speed_deg_s: float = 720.0
    max_jump_run: int = 12  # a run of at most this many frames between implausible jumps is rejected
    # Pose.
    min_markers: int = 1  # markers of one cube needed for a pose
    refine_min_faces: int = 3  # LM refinement of the PnP from this many faces on (DexWild: 3+)
    max_reprojection_px: float = 2.0  # RMS; a pose fitting its corners worse is no pose
    marker_outlier_px: float = 1.0  # a marker whose corners miss the joint pose by more is dropped
    ambiguity_ratio: float = 3.0  # single face: keep IPPE's 2nd solution if its error is within this factor
    # Corners.
    edge_refine: bool = True  # sub-pixel corners from line fits to the marker's outer edges
    edge_window_cells: float = 0.75  # half-length of the profile across an edge, in marker cells
    edge_samples: int = 16  # profiles per edge
    edge_passes: int = 2  # the second along the first's lines, with a narrower window
    min_cell_px: float = 1.5  # markers thinner than this (cells across an edge) are not refined
    # Search.
    search_margin: float = 0.35  # region around the predicted cube, as a share of its projected size
    min_search_margin_px: int = 24
    acquire_scale: float = 0.5  # whole-frame search for a lost cube at this scale (1.0: full resolution)
    detect_marker_px: float = 48.0  # a region is searched downscaled to about this marker size
    min_marker_px: float = 16.0  # the smallest marker (edge, full-resolution pixels) a lost cube is found by
    full_search_every: int = 0  # also search the whole frame every N frames (0: only while a cube is lost)
    threshold_windows: tuple[int, int, int] = (3, 13, 10)  # ArUco adaptive threshold windows (min, max, step)
    acquire_threshold_windows: tuple[int, int, int] = (5, 5, 10)  # whole-frame search: one cheap pass


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of the unrotated sensor and how the camera is mounted.

    Frames arrive as mounted: the upright (sensor) image turned clockwise by `rotation` degrees
    (devices.sim.mounted). K, D, width and height are the sensor's.
    """

    K: np.ndarray
    D: np.ndarray
    width: int
    height: int
    rotation: int = 0

    def __post_init__(self) -> None:
        if self.rotation not in (0, 90, 180, 270):
            raise TrackingError(f"camera rotation must be 0, 90, 180 or 270, got {self.rotation!r}")
        object.__setattr__(self, "K", np.asarray(self.K, np.float64).reshape(3, 3))
        object.__setattr__(self, "D", np.asarray(self.D, np.float64).ravel())

    @classmethod
    def from_intrinsics(cls, intr: CameraIntrinsics, rotation: int = 0) -> CameraModel:
        return cls(intr.K, np.asarray(intr.D, float), int(intr.width), int(intr.height), int(rotation))

    @classmethod
    def from_reader(cls, reader: EpisodeReader) -> CameraModel:
        """From the episode: /tracking/calibration and the tracking camera's `rotation` metadata."""
        intr = next((m.payload for m in reader.messages([T.TRACKING_CALIBRATION])), None)
        if not isinstance(intr, CameraIntrinsics):
            raise TrackingError(f"no {T.TRACKING_CALIBRATION} in the episode")
        cams = [d for d in reader.meta.devices.values() if d.get("kind") == "tracking_camera"]
        rotation = int(cams[0].get("rotation", 0) or 0) if cams else 0  # a foreign file may omit it
        return cls.from_intrinsics(intr, rotation)

    @property
    def delivered_size(self) -> tuple[int, int]:
        """(width, height) of the frames as they arrive."""
        return (self.height, self.width) if self.rotation in (90, 270) else (self.width, self.height)

    def to_sensor(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) in the delivered frame -> the sensor image."""
        x, y = uv[..., 0], uv[..., 1]
        w, h = self.width - 1, self.height - 1
        if self.rotation == 90:
            x, y = y, h - x
        elif self.rotation == 180:
            x, y = w - x, h - y
        elif self.rotation == 270:
            x, y = w - y, x
        return np.stack([x, y], axis=-1)

    def to_delivered(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) in the sensor image -> the delivered frame."""
        x, y = uv[..., 0], uv[..., 1]
        w, h = self.width - 1, self.height - 1
        if self.rotation == 90:
            x, y = h - y, x
        elif self.rotation == 180:
            x, y = w - x, h - y
        elif self.rotation == 270:
            x, y = y, w - x
        return np.stack([x, y], axis=-1)

    def project(self, pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Object points (n, 3) under pose (R, t) -> sensor pixels (n, 2), distortion included."""
        rvec, _ = cv2.Rodrigues(np.asarray(R, np.float64))
        uv, _ = cv2.projectPoints(np.asarray(pts, np.float64), rvec, np.asarray(t, np.float64), self.K, self.D)
        return uv.reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class Observation:
    """One frame's wrist pose in the camera's sensor frame: x_cam = R @ x_wrist + p."""

    R: np.ndarray  # (3, 3); the cube's orientation (the wrist frame keeps the cube's axes)
    p: np.ndarray  # (3,) metres
    n_markers: int  # markers of this cube detected
    n_faces: int  # faces in the final pose (outlier markers dropped)
    reprojection_px: float  # RMS corner reprojection error of the final pose
    # A single face's second IPPE solution (R, p, rms), when it fits almost as well: the pose is then
    # ambiguous in that frame alone and track_episode picks by continuity.
    alternative: tuple[np.ndarray, np.ndarray, float] | None = None

    @property
    def quat(self) -> np.ndarray:
        """Orientation as a unit quaternion (x, y, z, w)."""
        return Rotation.from_matrix(self.R).as_quat()


@dataclass(eq=False)
class WristTrack:
    """One hand's wrist poses over an episode's tracking frames (invalid frames hold NaN)."""

    t_ns: np.ndarray  # (N,) int64 frame capture times
    valid: np.ndarray  # (N,) bool
    p: np.ndarray  # (N, 3) metres, sensor frame of the tracking camera
    quat: np.ndarray  # (N, 4) x, y, z, w
    n_markers: np.ndarray  # (N,) int
    n_faces: np.ndarray  # (N,) int
    reprojection_px: np.ndarray  # (N,) NaN where no pose
    reasons: dict[str, int] = field(default_factory=dict)  # why frames are invalid: reason -> count

    @property
    def tracked_share(self) -> float:
        return float(np.mean(self.valid)) if len(self.valid) else 0.0


# ----- corners ------------------------------------------------------------------------------------
_NEXT = np.array([1, 2, 3, 0])
_PREV = np.array([3, 0, 1, 2])
_OPPOSITE = np.array([2, 3, 0, 1])
_ACROSS = np.linspace(-1.0, 1.0, 13)  # profile samples across an edge, in window half-lengths


def refine_corners(gray: np.ndarray, corners: np.ndarray, config: TrackingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel marker corners from straight-line fits to each marker's four outer edges.

    The outer edge of the black border against the white margin is a clean step, one cell wide on
    each side, so a short intensity profile across it locates the edge without touching the data
    bits. Two passes: along the detector's edges, then along the fitted lines. Returns the corners
    (n, 4, 2) and whether each marker refined reliably (n,); unreliable markers keep the detector's
    corners.
    """
    c0 = np.asarray(corners, np.float64).reshape(-1, 4, 2)
    n = len(c0)
    if n == 0:
        return c0, np.zeros(0, bool)
    h_img, w_img = gray.shape[:2]
    s = np.linspace(0.125, 0.875, config.edge_samples)[None, :, None]  # along the edge, clear of the corners
    u = _ACROSS
    c = c0
    ok = np.ones(n, bool)
    passes = ((config.edge_window_cells, 8.0), (0.5 * config.edge_window_cells, 3.0))[: config.edge_passes]
    for window_cells, r_max in passes:
        a = c.reshape(-1, 2)  # (E, 2): edge e of marker m runs from corner e to corner e + 1
        b = c[:, _NEXT].reshape(-1, 2)
        vec = b - a
        length = np.hypot(vec[:, 0], vec[:, 1])
        d = vec / np.maximum(length, 1e-9)[:, None]
        nrm = np.stack([d[:, 1], -d[:, 0]], axis=1)  # outward for ArUco's clockwise corner order
        mid = 0.5 * (a + b)
        inward = np.sum((mid - c.mean(axis=1).repeat(4, axis=0)) * nrm, axis=1) < 0
        nrm[inward] *= -1.0
        across = np.sum((mid - mid.reshape(n, 4, 2)[:, _OPPOSITE].reshape(-1, 2)) * nrm, axis=1)
        cell = (across / _CELLS).reshape(n, 4)
        ok &= cell.min(axis=1) >= config.min_cell_px
        r = np.clip(window_cells * across / _CELLS, 1.0, r_max)  # (E,)
        base = a[:, None, :] + (s * length[:, None, None]) * d[:, None, :]  # (E, M, 2)
        t = u[None, :] * r[:, None]  # (E, K)
        pts = base[:, :, None, :] + t[:, None, :, None] * nrm[:, None, None, :]  # (E, M, K, 2)
        # Sample from a float crop around the markers only (converting the whole frame costs more).
        flat = c.reshape(-1, 2)  # every sample lies within r_max of the marker outlines
        lo = np.maximum(np.floor(flat.min(axis=0)) - (r_max + 2), 0).astype(int)
        hi = np.minimum(np.ceil(flat.max(axis=0)) + (r_max + 3), [w_img, h_img]).astype(int)
        if np.any(hi <= lo):
            return c0, np.zeros(n, bool)
        crop = gray[lo[1] : hi[1], lo[0] : hi[0]].astype(np.float32)
        maps = (pts - lo).astype(np.float32).reshape(-1, len(u), 2)
        prof = cv2.remap(crop, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(pts.shape[:-1])
        grad = np.diff(prof, axis=-1)  # dark inside -> bright outside: the edge is a positive peak
        gmax = grad.max(axis=-1)
        wgt = np.maximum(grad - 0.3 * gmax[..., None], 0.0)
        tm = 0.5 * (t[:, 1:] + t[:, :-1])  # (E, K-1)
        seen = gmax >= 4.0  # (E, M): an edge is there at all (grey levels per sample step)
        off = np.where(seen, np.einsum("emk,ek->em", wgt, tm) / np.maximum(wgt.sum(axis=-1), 1e-9), 0.0)
        w = seen.astype(np.float64)
        ok &= (w.mean(axis=1).reshape(n, 4) >= 0.5).all(axis=1)
        # Each edge's line in its own frame: offset across = alpha + beta * (position along, as a
        # fraction of the edge). Weighted least squares, then again without the outliers; the
        # edge is within a pixel or two of the detector's, so this is the straight-line fit.
        sf = s[0, :, 0]
        for _ in range(2):
            s0, s1, s2 = w.sum(axis=1), w @ sf, w @ (sf * sf)
            t0, t1 = (w * off).sum(axis=1), (w * off) @ sf
            den = np.maximum(s0 * s2 - s1 * s1, 1e-12)
            beta = (s0 * t1 - s1 * t0) / den
            alpha = (t0 - beta * s1) / np.maximum(s0, 1e-12)
            res = np.abs(off - alpha[:, None] - beta[:, None] * sf)
            w = w * (res <= np.maximum(0.5, 3.0 * res.mean(axis=1, keepdims=True)))
        qm = a + alpha[:, None] * nrm  # a point of the line (along = 0) and its direction
        dirv = d + (beta / np.maximum(length, 1e-9))[:, None] * nrm
        dirv /= np.linalg.norm(dirv, axis=1, keepdims=True)
        # Corner k = line k-1 x line k.
        p1, d1 = qm.reshape(n, 4, 2), dirv.reshape(n, 4, 2)
        p0, d0 = p1[:, _PREV], d1[:, _PREV]
        det = d1[..., 0] * d0[..., 1] - d0[..., 0] * d1[..., 1]
        ok &= (np.abs(det) >= 0.15).all(axis=1)  # near-parallel neighbours: a thin sliver of a face
        rhs = p1 - p0
        along = (d1[..., 0] * rhs[..., 1] - rhs[..., 0] * d1[..., 1]) / np.where(np.abs(det) < 1e-9, 1e-9, det)
        c = np.where(ok[:, None, None], p0 + along[..., None] * d0, c0)
    # A corner that moved more than a cell (or 3 px) was not a small correction: distrust the marker.
    moved = np.linalg.norm(c - c0, axis=2).max(axis=1)
    ok &= moved <= np.maximum(3.0, cell.min(axis=1))
    return np.where(ok[:, None, None], c, c0), ok


# ----- pose ---------------------------------------------------------------------------------------
def _rms(obj: np.ndarray, img: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Per-point reprojection error (n,) in pixels."""
    uv, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.D)
    return np.linalg.norm(uv.reshape(-1, 2) - img, axis=1)


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    cos = (np.trace(Ra.T @ Rb) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _set_windows(p: cv2.aruco.DetectorParameters, windows: tuple[int, int, int]) -> None:
    p.adaptiveThreshWinSizeMin, p.adaptiveThreshWinSizeMax, p.adaptiveThreshWinSizeStep = (int(w) for w in windows)


@dataclass
class _SideState:
    R: np.ndarray | None = None  # last cube pose seen (cube -> camera)
    t: np.ndarray | None = None
    frame: int = -1
    prev_t: np.ndarray | None = None  # the pose one frame before that, for a velocity guess
    prev_frame: int = -1


class WristTracker:
    """Stateful per-episode tracker of one or two wrist cubes in one tracking camera's frames."""

    def __init__(self, camera: CameraModel, sides: Sequence[str], config: TrackingConfig | None = None) -> None:
        self.camera = camera
        self.config = config or TrackingConfig()
        self.sides = tuple(sides)
        self.cubes: dict[str, WristCube] = {s: wrist_cube(s) for s in self.sides}
        self._side_of = {i: s for s, cube in self.cubes.items() for i in cube.marker_ids}
        self._offset = np.asarray(WRIST_OFFSET_M, np.float64)
        dictionary = cv2.aruco.getPredefinedDictionary(next(iter(self.cubes.values())).dictionary)
        self._roi_params = self._params()
        self._roi_detector = cv2.aruco.ArucoDetector(dictionary, self._roi_params)
        acquire = self._params()
        _set_windows(acquire, self.config.acquire_threshold_windows)
        w, h = camera.delivered_size
        acquire.minMarkerPerimeterRate = 4.0 * self.config.min_marker_px / max(w, h)  # scale-free: a rate
        self._acquire_detector = cv2.aruco.ArucoDetector(dictionary, acquire)
        self.last_reasons: dict[str, str | None] = {s: None for s in self.sides}
        self._reliable: dict[int, bool] = {}
        self.reset()

    def _params(self) -> cv2.aruco.DetectorParameters:
        p = cv2.aruco.DetectorParameters()
        _set_windows(p, self.config.threshold_windows)
        # The default (0.125) merges the markers of two adjacent cube faces whose corners nearly touch
        # in the image, losing one of them; duplicates are filtered by id instead.
        p.minMarkerDistanceRate = 0.05
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # refine_corners does it, better
        return p

    def reset(self) -> None:
        """Forget where the cubes were (a new episode, or after a cut in the stream)."""
        self._frame = -1
        self._state = {s: _SideState() for s in self.sides}

    # ----- per frame ------------------------------------------------------------------------------
    def decode(self, jpeg: bytes) -> np.ndarray | None:
        """The frame as a grayscale image (as delivered, not yet turned upright)."""
        return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)

    def track(self, jpeg: bytes) -> dict[str, Observation | None]:
        """The wrist pose of each side in this frame (None where there is none; see last_reasons)."""
        gray = self.decode(jpeg)
        if gray is None:
            self._frame += 1
            self.last_reasons = {s: BAD_FRAME for s in self.sides}
            return {s: None for s in self.sides}
        return self.track_gray(gray)

    def track_gray(self, gray: np.ndarray) -> dict[str, Observation | None]:
        """As `track`, on an already decoded grayscale frame (as delivered)."""
        self._frame += 1
        w, h = self.camera.delivered_size
        if gray.shape[:2] != (h, w):
            raise TrackingError(f"frame is {gray.shape[1]}x{gray.shape[0]}, the calibration says {w}x{h} "
                                f"(rotation {self.camera.rotation})")
        markers = self._detect(gray)
        out: dict[str, Observation | None] = {}
        for side in self.sides:
            found = {i: c for i, c in markers.items() if self._side_of[i] == side}
            obs, reason = self._pose(side, found)
            out[side] = obs
            self.last_reasons[side] = reason
            if obs is not None:
                st = self._state[side]
                cube_t = obs.p - obs.R @ self._offset
                st.prev_t, st.prev_frame = st.t, st.frame
                st.R, st.t, st.frame = obs.R, cube_t, self._frame
        return out

    def _regions(self, gray: np.ndarray) -> list[_Region]:
        """Where to search: around each cube's predicted outline, plus whatever a whole-frame search
        finds while a cube is lost."""
        cfg = self.config
        boxes: list[_Region] = []
        lost = False
        for side, st in self._state.items():
            if st.R is None or st.frame != self._frame - 1:
                lost = True
                continue
            verts = self.cubes[side].vertices()
            t_next = st.t if st.prev_t is None or st.prev_frame != st.frame - 1 else 2 * st.t - st.prev_t
            uv = self.camera.to_delivered(np.concatenate([self.camera.project(verts, st.R, x) for x in (st.t, t_next)]))
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            margin = max(cfg.search_margin * float(np.max(hi - lo)), cfg.min_search_margin_px)
            marker_px = self.cubes[side].marker_edge_m * self.camera.K[0, 0] / max(min(st.t[2], t_next[2]), 1e-3)
            boxes.append(_Region(*(lo - margin), *(hi + margin), marker_px))
        if lost or (cfg.full_search_every and self._frame % cfg.full_search_every == 0):
            boxes.extend(self._acquire(gray))
        h, w = gray.shape[:2]
        return _merge([b.clipped(w, h) for b in boxes if b.clipped(w, h).area > 64])

    def _acquire(self, gray: np.ndarray) -> list[_Region]:
        """A whole-frame search (downscaled: cheap) for any cube: regions around what it finds."""
        scale = self.config.acquire_scale
        small = gray if scale >= 1.0 else cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        corners, ids, _ = self._acquire_detector.detectMarkers(small)  # perimeter bounds set in __init__
        if ids is None:
            return []
        by_side: dict[str, list[np.ndarray]] = {}
        for c, i in zip(corners, ids.ravel()):
            side = self._side_of.get(int(i))
            if side is not None:
                # INTER_AREA maps pixel centres by (x + 0.5) / scale - 0.5.
                by_side.setdefault(side, []).append((c.reshape(4, 2) + 0.5) / scale - 0.5)
        boxes = []
        for cs in by_side.values():
            uv = np.concatenate(cs)
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            margin = max(1.2 * float(np.max(hi - lo)), self.config.min_search_margin_px)  # neighbour faces too
            marker_px = max(float(np.max(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1))) for c in cs)
            boxes.append(_Region(*(lo - margin), *(hi + margin), marker_px))
        return boxes

    def _detect(self, gray: np.ndarray) -> dict[int, np.ndarray]:
        """Markers of the tracked cubes: id -> refined corners (4, 2) in the sensor image."""
        found: dict[int, np.ndarray] = {}
        size: dict[int, float] = {}
        target = self.config.detect_marker_px
        for reg in self._regions(gray):
            # Detection needs only a few pixels per marker cell: a near (large) cube is searched
            # downscaled, and its corners refined at full resolution below. Halving only:
            # INTER_AREA is fast, and exact about pixel centres, for whole factors.
            halvings = int(np.clip(np.floor(np.log2(max(reg.marker_px, 1.0) / target)), 0, 3))
            scale, k = 0.5**halvings, 2**halvings
            x0, y0 = int(reg.x0), int(reg.y0)
            x1, y1 = x0 + (int(reg.x1) - x0) // k * k, y0 + (int(reg.y1) - y0) // k * k
            crop = gray[y0:y1, x0:x1]
            if halvings:
                crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            # Candidates far smaller than a marker (its data bits: many little squares) are most
            # of the detector's work: bound the perimeter by the marker size expected here.
            params = self._roi_params
            params.minMarkerPerimeterRate = 1.5 * max(reg.marker_px * scale, 8.0) / max(crop.shape)
            params.maxMarkerPerimeterRate = 6.0 * max(reg.marker_px, reg.marker_px_max) * scale / max(crop.shape)
            self._roi_detector.setDetectorParameters(params)
            corners, ids, _ = self._roi_detector.detectMarkers(crop)
            if ids is None:
                continue
            for c, i in zip(corners, ids.ravel()):
                i = int(i)
                if i not in self._side_of:
                    continue
                c = (c.reshape(4, 2).astype(np.float64) + 0.5) / scale - 0.5 + (x0, y0)
                perimeter = float(np.sum(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))
                if perimeter > size.get(i, 0.0):  # a duplicate id: keep the larger (nearer) one
                    found[i], size[i] = c, perimeter
        if not found:
            return {}
        ids = list(found)
        raw = np.stack([found[i] for i in ids])
        if self.config.edge_refine:
            refined, reliable = refine_corners(gray, raw, self.config)
        else:
            refined, reliable = raw, np.ones(len(ids), bool)
        self._reliable = {i: bool(r) for i, r in zip(ids, reliable)}
        sensor = self.camera.to_sensor(refined)
        return {i: sensor[k] for k, i in enumerate(ids)}

    def _pose(self, side: str, found: dict[int, np.ndarray]) -> tuple[Observation | None, str | None]:
        cfg, cube, cam = self.config, self.cubes[side], self.camera
        if not found:
            return None, NOT_DETECTED
        n_markers = len(found)
        if n_markers < cfg.min_markers:
            return None, TOO_FEW_MARKERS
        # Markers whose corners did not refine are left out of the pose when others did; they still
        # tell a single face's two mirrored solutions apart.
        ids = [i for i in found if self._reliable.get(i, True)] or list(found)
        extra = [i for i in found if i not in ids]
        alternative = None
        for attempt in range(2):  # a second pass without the worst marker, if it is an outlier
            obj = cube.object_points(ids).astype(np.float64)
            img = np.concatenate([found[i] for i in ids])
            if len(ids) == 1:
                sols = self._ippe(obj, img, side, extra, found)
                (rvec, tvec, _), alternative = sols[0], (sols[1] if len(sols) > 1 else None)
            else:
                ok, rvec, tvec = cv2.solvePnP(obj, img, cam.K, cam.D, flags=cv2.SOLVEPNP_SQPNP)
                if not ok:
                    return None, POOR_FIT
                if len(ids) >= cfg.refine_min_faces:
                    rvec, tvec = cv2.solvePnPRefineLM(obj, img, cam.K, cam.D, rvec, tvec)
                alternative = None
            per_point = _rms(obj, img, rvec, tvec, cam)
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
            alternative = (R2, tvec2.ravel() + R2 @ self._offset, err2)
        return Observation(R, t + R @ self._offset, n_markers, len(ids), rms, alternative), None

    def _ippe(self, obj: np.ndarray, img: np.ndarray, side: str, extra: list[int],
              found: dict[int, np.ndarray]) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """A single face's solutions, the likelier first; the second only if it is still plausible
        (a face seen nearly head-on fits two mirrored tilts about equally well). Other markers of
        the cube, even with rough corners, decide between them; else the one nearer the last pose
        seen (if recent) goes first, else the better-fitting one."""
        cam = self.camera
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, cam.K, cam.D, flags=cv2.SOLVEPNP_IPPE)
        sols = sorted(((rvecs[k], tvecs[k], float(np.ravel(errs)[k])) for k in range(n)), key=lambda s: s[2])
        sols = [s for s in sols if s[2] <= self.config.ambiguity_ratio * max(sols[0][2], 0.05)]
        if len(sols) > 1 and extra:
            obj2 = self.cubes[side].object_points(extra).astype(np.float64)
            img2 = np.concatenate([found[i] for i in extra])
            votes = [float(np.sqrt(np.mean(_rms(obj2, img2, r, t, cam) ** 2))) for r, t, _ in sols]
            order = np.argsort(votes)
            if votes[order[0]] < 0.5 * votes[order[1]]:
                return [sols[order[0]]]
        st = self._state[side]
        if len(sols) > 1 and st.R is not None and self._frame - st.frame <= 15:
            sols.sort(key=lambda s: _angle_deg(cv2.Rodrigues(s[0])[0], st.R))
        return sols


@dataclass(frozen=True)
class _Region:
    """A search region (x0, y0, x1, y1) of the delivered frame and the size of a marker in it."""

    x0: float
    y0: float
    x1: float
    y1: float
    marker_px: float  # expected marker edge, pixels (the smallest, in a merged region)
    marker_px_max: float = 0.0  # the largest (merged regions); 0: marker_px

    @property
    def area(self) -> float:
        return max(self.x1 - self.x0, 0.0) * max(self.y1 - self.y0, 0.0)

    def clipped(self, w: int, h: int) -> _Region:
        return _Region(max(np.floor(self.x0), 0), max(np.floor(self.y0), 0),
                       min(np.ceil(self.x1) + 1, w), min(np.ceil(self.y1) + 1, h), self.marker_px, self.marker_px_max)

    def overlaps(self, o: _Region) -> bool:
        return self.x0 < o.x1 and o.x0 < self.x1 and self.y0 < o.y1 and o.y0 < self.y1


def _merge(regions: list[_Region]) -> list[_Region]:
    """Overlapping regions merged into their bounding box (a marker is then searched once), at the
    finer of their scales."""
    regions = list(regions)
    i = 0
    while i < len(regions):
        j = next((j for j in range(i + 1, len(regions)) if regions[i].overlaps(regions[j])), None)
        if j is None:
            i += 1
            continue
        a, b = regions[i], regions.pop(j)
        regions[i] = _Region(min(a.x0, b.x0), min(a.y0, b.y0), max(a.x1, b.x1), max(a.y1, b.y1),
                             min(a.marker_px, b.marker_px),
                             max(a.marker_px, b.marker_px, a.marker_px_max, b.marker_px_max))
        i = 0  # the grown region may now overlap an earlier one
    return regions


# ----- per episode --------------------------------------------------------------------------------
def _resolve_ambiguity(t_ns: np.ndarray, obs: list[Observation | None]) -> list[Observation | None]:
    """Pick each ambiguous frame's pose by continuity: a Viterbi pass over the candidates (the pose,
    plus a single face's second solution), cost = rotation change + position change between
    consecutive observed frames (weaker across long gaps) + reprojection error."""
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
        weight = 1.0 / (1.0 + dt / 0.1)
        prev, cur = cands[j - 1], cands[j]
        trans = np.array([[weight * (_angle_deg(a[0], b[0]) + 100.0 * np.linalg.norm(a[1] - b[1])) for a in prev]
                          for b in cur])  # (cur, prev)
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
            out[k] = Observation(R, p, o.n_markers, o.n_faces, rms, (o.R, o.p, o.reprojection_px))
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
        return speed <= config.max_speed_m_s and _angle_deg(R[i], R[j]) / dt <= config.max_angular_speed_deg_s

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


def track_episode(
    frames: Iterable[tuple[int, bytes]],
    camera: CameraModel,
    sides: Sequence[str],
    config: TrackingConfig | None = None,
) -> dict[str, WristTrack]:
    """Track every frame (t_ns, JPEG) of an episode, then resolve ambiguities and reject jumps."""
    config = config or TrackingConfig()
    tracker = WristTracker(camera, sides, config)
    times: list[int] = []
    per_side: dict[str, list[Observation | None]] = {s: [] for s in sides}
    why: dict[str, list[str | None]] = {s: [] for s in sides}
    for t_ns, jpeg in frames:
        times.append(int(t_ns))
        result = tracker.track(jpeg)
        for s in sides:
            per_side[s].append(result[s])
            why[s].append(tracker.last_reasons[s])
    t = np.asarray(times, np.int64)
    out: dict[str, WristTrack] = {}
    for s in sides:
        obs = _resolve_ambiguity(t, per_side[s])
        n = len(obs)
        valid = np.array([o is not None for o in obs], bool)
        p = np.full((n, 3), np.nan)
        R = np.full((n, 3, 3), np.nan)
        quat = np.full((n, 4), np.nan)
        n_markers = np.array([o.n_markers if o is not None else 0 for o in obs], np.int32)
        n_faces = np.array([o.n_faces if o is not None else 0 for o in obs], np.int32)
        rms = np.array([o.reprojection_px if o is not None else np.nan for o in obs])
        if valid.any():
            p[valid] = np.stack([o.p for o in obs if o is not None])
            R[valid] = np.stack([o.R for o in obs if o is not None])
            quat[valid] = Rotation.from_matrix(R[valid]).as_quat()
        jumps = reject_jumps(t, p, R, valid, config)
        reasons = Counter(r for r in why[s] if r is not None)
        if jumps.any():
            reasons[JUMP_REJECTED] = int(jumps.sum())
            valid &= ~jumps
            p[jumps], quat[jumps], rms[jumps] = np.nan, np.nan, np.nan
        out[s] = WristTrack(t, valid, p, quat, n_markers, n_faces, rms, dict(reasons))
    return out


def tracking_frames(reader: EpisodeReader) -> Iterable[tuple[int, bytes]]:
    """(capture time, JPEG) of the episode's tracking-camera frames."""
    for m in reader.messages([T.TRACKING_IMAGE]):
        yield m.publish_time_ns, m.payload.data


def track_reader(
    reader: EpisodeReader, sides: Sequence[str], config: TrackingConfig | None = None
) -> dict[str, WristTrack]:
    """Track an episode read through recorder.format (camera model from the file itself)."""
    return track_episode(tracking_frames(reader), CameraModel.from_reader(reader), sides, config)
