"""Wrist tracking: the wrist cube's ArUco markers in the tracking-camera frames -> wrist poses.

Per frame (WristTracker): decode (grayscale; optionally at half size while every cube is near,
TrackingConfig.half_decode_marker_px), find the markers near where each cube was last seen, or by a
downscaled whole-frame search for a lost cube, refine every marker's corners to sub-pixel by fitting
lines to its four outer edges (tracking_search, tracking_corners), then one PnP over all visible
markers of a cube (tracking_pose). Poses are in the camera's unrotated sensor frame (the frame of
/tracking/calibration and of the simulated ground truth), whatever the camera's mounting.

Per episode (EpisodeTracker, track_episode, track_reader): the frames to track are chosen for the
rate the caller needs (all of them by default), a single face's two-fold pose ambiguity is resolved
by continuity (Viterbi over the whole sequence), then short runs that jump implausibly are marked
invalid (tracking_temporal). Invalid frames hold NaN, never a held or sentinel pose.

A stereo camera (StereoCameraModel: the episode has /tracking/calibration_right, its frames are
left|right side by side) is tracked over both views (tracking_stereo): markers found and refined in
each half, one pose fitted to the corners of both eyes, in the left eye's frame. Its frames are
always decoded at full size (half_decode_marker_px applies to mono cameras only).

The settings and reasons live in tracking_config; every public name of the modules above is
importable from here.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from contract import topics as T
from contract.wrist_cube import WristCube, wrist_cube
from contract.reader import EpisodeReader
from trainer.process.tracking_camera import CameraModel, StereoCameraModel, camera_from_reader
from trainer.process.tracking_config import (
    BAD_FRAME,
    JUMP_REJECTED,
    NOT_DETECTED,
    POOR_FIT,
    TOO_FEW_MARKERS,
    TrackingConfig,
    TrackingError,
)
from trainer.process.tracking_corners import refine_corners
from trainer.process.tracking_pose import Observation, solve_pose
from trainer.process.tracking_search import MarkerFinder, Prediction
from trainer.process.tracking_stereo import StereoMarkerFinder, for_side, solve_stereo_pose
from trainer.process.tracking_temporal import reject_jumps, resolve_ambiguity

_resolve_ambiguity = resolve_ambiguity  # the name the tests have always used

__all__ = [
    "BAD_FRAME", "JUMP_REJECTED", "NOT_DETECTED", "POOR_FIT", "TOO_FEW_MARKERS", "Camera", "CameraModel",
    "EpisodeTracker", "Observation", "StereoCameraModel", "TrackingConfig", "TrackingError", "WristTrack",
    "WristTracker", "camera_fps", "camera_from_reader", "refine_corners", "reject_jumps", "resolve_ambiguity",
    "track_episode", "track_reader", "tracking_frames",
]

Camera = CameraModel | StereoCameraModel  # what the trackers take


@dataclass(eq=False)
class WristTrack:
    """One hand's wrist poses over an episode's tracked frames (invalid frames hold NaN)."""

    t_ns: np.ndarray  # (N,) int64 frame capture times
    valid: np.ndarray  # (N,) bool
    p: np.ndarray  # (N, 3) metres, sensor frame of the tracking camera
    quat: np.ndarray  # (N, 4) x, y, z, w
    n_markers: np.ndarray  # (N,) int
    n_faces: np.ndarray  # (N,) int
    reprojection_px: np.ndarray  # (N,) NaN where no pose
    reasons: dict[str, int] = field(default_factory=dict)  # why frames are invalid: reason -> count
    n_views: np.ndarray | None = None  # (N,) int: eyes the pose rests on (stereo 1-2, mono 1; 0: no pose)

    @property
    def tracked_share(self) -> float:
        return float(np.mean(self.valid)) if len(self.valid) else 0.0


@dataclass
class _SideState:
    R: np.ndarray | None = None  # last cube pose seen (cube -> camera)
    t: np.ndarray | None = None
    frame: int = -1
    prev_t: np.ndarray | None = None  # the pose one frame before that, for a velocity guess
    prev_frame: int = -1


class WristTracker:
    """Stateful per-episode tracker of one or two wrist cubes in one tracking camera's frames."""

    def __init__(self, camera: Camera, sides: Sequence[str], config: TrackingConfig | None = None) -> None:
        self.camera = camera
        self.config = config or TrackingConfig()
        self.sides = tuple(sides)
        self.cubes: dict[str, WristCube] = {s: wrist_cube(s) for s in self.sides}
        self.stereo = isinstance(camera, StereoCameraModel)
        self._finder: MarkerFinder | StereoMarkerFinder = (
            StereoMarkerFinder(camera, self.cubes, self.config) if isinstance(camera, StereoCameraModel)
            else MarkerFinder(camera, self.cubes, self.config))
        self.last_reasons: dict[str, str | None] = {s: None for s in self.sides}
        self.last_scale = 1.0  # the size the last frame was decoded at (1.0 or 0.5)
        self.reset()

    def reset(self) -> None:
        """Forget where the cubes were (a new episode, or after a cut in the stream)."""
        self._frame = -1
        self._state = {s: _SideState() for s in self.sides}

    # ----- per frame ------------------------------------------------------------------------------
    def decode(self, jpeg: bytes, scale: float = 1.0) -> np.ndarray | None:
        """The frame as a grayscale image (as delivered, not yet turned upright), at full or half size."""
        flag = cv2.IMREAD_REDUCED_GRAYSCALE_2 if scale == 0.5 else cv2.IMREAD_GRAYSCALE
        return cv2.imdecode(np.frombuffer(jpeg, np.uint8), flag)

    def track(self, jpeg: bytes) -> dict[str, Observation | None]:
        """The wrist pose of each side in this frame (None where there is none; see last_reasons)."""
        scale = self._decode_scale()
        image = self.decode(jpeg, scale)
        if image is None:
            self._frame += 1
            self.last_reasons = {s: BAD_FRAME for s in self.sides}
            return {s: None for s in self.sides}
        return self._track_image(image, scale)

    def track_gray(self, gray: np.ndarray) -> dict[str, Observation | None]:
        """As `track`, on an already decoded full-size grayscale frame (as delivered)."""
        return self._track_image(gray, 1.0)

    def _track_image(self, image: np.ndarray, scale: float) -> dict[str, Observation | None]:
        self._frame += 1
        self.last_scale = scale
        w, h = self.camera.delivered_size
        expected = (h, w) if scale == 1.0 else (-(-h // 2), -(-w // 2))  # libjpeg rounds a halved size up
        if image.shape[:2] != expected:
            raise TrackingError(_size_mismatch(image.shape[1], image.shape[0], scale, self.camera))
        predictions = self._predictions(self._frame)
        cfg = self.config
        search_all = len(predictions) < len(self.sides) or bool(
            cfg.full_search_every and self._frame % cfg.full_search_every == 0)
        if isinstance(self._finder, StereoMarkerFinder):
            views = self._finder.find(image, predictions, search_all)
        else:
            markers, reliable = self._finder.find(image, scale, predictions, search_all)
        out: dict[str, Observation | None] = {}
        for side in self.sides:
            st = self._state[side]
            last_R = st.R if st.R is not None and self._frame - st.frame <= cfg.ambiguity_recent_frames else None
            if isinstance(self._finder, StereoMarkerFinder):
                mine = tuple(for_side(v, self._finder.side_of, side) for v in views)
                obs, reason = solve_stereo_pose(mine, self.cubes[side], self.camera, cfg, last_R)
            else:
                found = {i: c for i, c in markers.items() if self._finder.side_of[i] == side}
                obs, reason = solve_pose(found, reliable, self.cubes[side], self.camera, cfg, last_R)
            out[side] = obs
            self.last_reasons[side] = reason
            if obs is not None:
                st.prev_t, st.prev_frame = st.t, st.frame
                st.R, st.t, st.frame = obs.R, obs.cube_t, self._frame
        return out

    def _predictions(self, frame: int) -> dict[str, Prediction]:
        """Where each cube seen in the frame before `frame` should be in it (constant velocity)."""
        out = {}
        for side, st in self._state.items():
            if st.R is None or st.frame != frame - 1:
                continue
            t_next = st.t if st.prev_t is None or st.prev_frame != st.frame - 1 else 2 * st.t - st.prev_t
            out[side] = Prediction(st.R, st.t, t_next)
        return out

    def _decode_scale(self) -> float:
        """Half size when every cube was seen in the last frame with markers of at least
        half_decode_marker_px (and a whole-frame search is not due); else full size."""
        cfg, frame = self.config, self._frame + 1
        if cfg.half_decode_marker_px <= 0 or (cfg.full_search_every and frame % cfg.full_search_every == 0):
            return 1.0
        if isinstance(self._finder, StereoMarkerFinder):
            return 1.0  # the halves are searched at full size (no half-size path for stereo)
        predictions = self._predictions(frame)
        if len(predictions) < len(self.sides):
            return 1.0
        near = all(self._finder.predicted_marker_px(s, p) >= cfg.half_decode_marker_px for s, p in predictions.items())
        return 0.5 if near else 1.0


def _size_mismatch(width: int, height: int, scale: float, camera: Camera) -> str:
    """What is wrong when a frame's size is not the calibration's, and what to check."""
    w, h = camera.delivered_size
    if isinstance(camera, StereoCameraModel):
        return (f"frame is {width}x{height}, the stereo calibration says two {w // 2}x{h} eyes side by side "
                f"({w}x{h}): the episode's /tracking/calibration(_right) do not describe its frames")
    hint = (f"; it looks like a side-by-side stereo frame, which needs {T.TRACKING_CALIBRATION_RIGHT} in the episode"
            if scale == 1.0 and (width, height) == (2 * w, h) else "")
    return (f"frame is {width}x{height} at scale {scale:g}, the calibration says {w}x{h} "
            f"(rotation {camera.rotation}){hint}")


# ----- per episode --------------------------------------------------------------------------------
class EpisodeTracker:
    """Tracks an episode's frames as they are read, in time order (`add`), then resolves single-face
    ambiguities and rejects jumps over the whole sequence (`finish`).

    rate_hz: the pose rate the caller needs; with the camera's nominal frame_hz, frames beyond it
    are skipped without being decoded (either None: every frame is tracked).
    """

    def __init__(self, camera: Camera, sides: Sequence[str], config: TrackingConfig | None = None,
                 rate_hz: float | None = None, frame_hz: float | None = None) -> None:
        self.config = config or TrackingConfig()
        self.sides = tuple(sides)
        self._tracker = WristTracker(camera, self.sides, self.config)
        self._spacing_ns = _spacing_ns(rate_hz, frame_hz)
        self._times: list[int] = []
        self._obs: dict[str, list[Observation | None]] = {s: [] for s in self.sides}
        self._why: dict[str, list[str | None]] = {s: [] for s in self.sides}
        self.decoded_half = 0  # frames decoded at half size (the rest at full size)

    @classmethod
    def for_reader(cls, reader: EpisodeReader, sides: Sequence[str], config: TrackingConfig | None = None,
                   rate_hz: float | None = None) -> EpisodeTracker:
        """For an episode read through contract: camera model and frame rate from the file
        (its calibration is read here, mono or stereo; the frames are the caller's to `add`, e.g. while
        it reads the episode's other streams in the same pass)."""
        return cls(camera_from_reader(reader), sides, config, rate_hz, camera_fps(reader))

    def wants(self, t_ns: int) -> bool:
        """Whether the frame captured at t_ns is to be tracked (frames come in time order)."""
        return not self._times or t_ns - self._times[-1] >= self._spacing_ns

    def add(self, t_ns: int, jpeg: bytes) -> None:
        """Track one frame (call only for frames `wants` accepts)."""
        self._times.append(int(t_ns))
        result = self._tracker.track(jpeg)
        self.decoded_half += self._tracker.last_scale == 0.5
        for s in self.sides:
            self._obs[s].append(result[s])
            self._why[s].append(self._tracker.last_reasons[s])

    def finish(self) -> dict[str, WristTrack]:
        t = np.asarray(self._times, np.int64)
        return {s: _episode_track(t, self._obs[s], self._why[s], self.config) for s in self.sides}


def _spacing_ns(rate_hz: float | None, frame_hz: float | None) -> float:
    """Least time between tracked frames: a period of the wanted rate less half a frame (stamps
    jitter); 0 (every frame) without a rate or a known frame rate, or when they are about equal."""
    if not rate_hz or not frame_hz or rate_hz <= 0 or frame_hz <= 0:
        return 0.0
    spacing = 1e9 / rate_hz - 0.5e9 / frame_hz
    return spacing if spacing > 0.5e9 / frame_hz else 0.0


def _episode_track(t: np.ndarray, obs: list[Observation | None], why: list[str | None],
                   config: TrackingConfig) -> WristTrack:
    obs = resolve_ambiguity(t, obs, config)
    n_views = np.array([o.n_views if o is not None else 0 for o in obs], np.int32)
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
    reasons = Counter(r for r in why if r is not None)
    if jumps.any():
        reasons[JUMP_REJECTED] = int(jumps.sum())
        valid &= ~jumps
        p[jumps], quat[jumps], rms[jumps] = np.nan, np.nan, np.nan
        n_views[jumps] = 0
    return WristTrack(t, valid, p, quat, n_markers, n_faces, rms, dict(reasons), n_views)


def track_episode(
    frames: Iterable[tuple[int, bytes]],
    camera: Camera,
    sides: Sequence[str],
    config: TrackingConfig | None = None,
    rate_hz: float | None = None,
) -> dict[str, WristTrack]:
    """Track the frames (t_ns, JPEG) of an episode, then resolve ambiguities and reject jumps.
    rate_hz: track only enough frames for poses at this rate (None: every frame)."""
    frames = list(frames)
    t = np.array([t for t, _ in frames], np.int64)
    frame_hz = 1e9 / float(np.median(np.diff(t))) if rate_hz and len(t) > 2 else None
    tracker = EpisodeTracker(camera, sides, config, rate_hz, frame_hz)
    for t_ns, jpeg in frames:
        if tracker.wants(t_ns):
            tracker.add(t_ns, jpeg)
    return tracker.finish()


def camera_fps(reader: EpisodeReader) -> float | None:
    """The tracking camera's nominal frame rate from the episode's device metadata, if it says."""
    cams = [d for d in reader.meta.devices.values() if d.get("kind") == "tracking_camera"]
    fps = cams[0].get("fps") if cams else None
    return float(fps) if isinstance(fps, (int, float)) and fps > 0 else None


def tracking_frames(reader: EpisodeReader) -> Iterable[tuple[int, bytes]]:
    """(capture time, JPEG) of the episode's tracking-camera frames."""
    for m in reader.messages([T.TRACKING_IMAGE]):
        yield m.publish_time_ns, m.payload.data


def track_reader(
    reader: EpisodeReader, sides: Sequence[str], config: TrackingConfig | None = None, rate_hz: float | None = None
) -> dict[str, WristTrack]:
    """Track an episode read through contract (camera model from the file itself), streaming
    its frames; rate_hz as for EpisodeTracker."""
    tracker = EpisodeTracker.for_reader(reader, sides, config, rate_hz)
    for t_ns, jpeg in tracking_frames(reader):
        if tracker.wants(t_ns):
            tracker.add(t_ns, jpeg)
    return tracker.finish()
