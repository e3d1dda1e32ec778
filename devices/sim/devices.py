"""Simulated twins of every device kind, all looking at one shared :class:`SimWorld`.

Each device's output is a pure function of scene time (`sample(t)`), so the offline simulator can
call it directly in time order and get exactly what the paced devices deliver. `read()` paces it
like hardware: capture k happens at scene time t_k = k / fps (host time epoch + t_k) and the reading
arrives `latency_ms` later, plus a seeded delay of up to `simulation.timestamp_jitter_ms`. Like a
driver's buffer queue, about 50 ms of frames wait for a reader that falls behind (a short stall
costs nothing); a reader later than that loses the oldest frames instead of receiving the whole
backlog. Ground-truth readings (/sim/...) carry their exact capture
time; the others carry none, like a camera without timestamps, and the recorder subtracts the
configured latency.
"""
from __future__ import annotations

import logging
import math
import threading
import zlib
from abc import abstractmethod
from typing import Sequence

import cv2
import numpy as np

from contract import topics
from devices.base import Device, DeviceError, Reading, TopicInfo
from devices.clock import Clock
from devices.config import (
    DeviceConfig,
    GloveConfig,
    PalmCameraConfig,
    RobotConfig,
    TrackingCameraConfig,
)
from contract.hands import hand_joints
from contract.samples import CameraIntrinsics, JointPositions, JpegImage, JsonRecord, Pose, Skeleton
from contract.stereo import baseline_m, extrinsics
from devices.sim.geometry import quat_from_matrix
from devices.sim.hand_model import hand_skeleton
from devices.sim.palm import PalmRenderer
from devices.sim.render import CubeView, TrackingRenderer, default_camera_matrix
from devices.registry import DRIVERS, DeviceContext
from devices.stereo_calibration import stereo_pair
from devices.sim.world import SimWorld
from contract.frames import mounted
from contract.wrist_cube import wrist_cube

log = logging.getLogger(__name__)

_SIDE_SEED = {"left": 1, "right": 2}
# The right eye's sensor noise is the renderer's noise tile read at another per-frame offset (half
# its 61 x 61 cycle away), so the two eyes of one frame never carry the same noise.
_RIGHT_NOISE_KEY = 1861


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise DeviceError("JPEG encoding failed")
    return buf.tobytes()


def _pose(R: np.ndarray, p: np.ndarray, frame_id: str) -> Pose:
    return Pose(position=np.array(p, dtype=float), orientation=quat_from_matrix(R), frame_id=frame_id)


class SimDevice(Device):
    """Pacing, latency and unplugging shared by all simulated devices.

    Pacing waits on `clock` (the recorder's: live, or virtual for fast simulation).
    `unplug()` / `replug()` may be called from any thread (tests use them to pull a cable): while
    unplugged, `open()` and `read()` raise DeviceError, a blocked `read()` wakes at once, and a
    session opened before the unplug stays dead until the device is opened again.
    """

    QUEUE_S = 0.05  # how much a late reader finds queued (V4L2 keeps ~4 buffers, a serial port more)

    def __init__(self, config: DeviceConfig, world: SimWorld, epoch_mono_ns: int, clock: Clock | None = None) -> None:
        if config.fps <= 0:
            raise ValueError(f"{config.name}: fps must be positive")
        self.config = config
        self.world = world
        self.epoch_mono_ns = int(epoch_mono_ns)
        self.name = config.name
        self.fps = float(config.fps)
        self.latency_ns = int(round(config.latency_ms * 1e6))
        # Delivery jitter (SimulationConfig.timestamp_jitter_ms), below half a frame period so a
        # device's readings keep their order; drawn per capture, seeded, so runs repeat.
        jitter_ms = float(world.config.timestamp_jitter_ms)
        self.jitter_max_ns = int(min(jitter_ms * 1e6, 0.5e9 / self.fps))
        self._jitter_seed = [int(world.config.seed) & 0xFFFFFFFF, zlib.crc32(config.name.encode())]
        self.queue_frames = max(1, round(self.QUEUE_S * self.fps))
        self.clock = clock or Clock()
        self._lock = threading.Lock()
        self._unplug_event = self.clock.event()
        self._generation = 0  # bumped by unplug(); a session from an older generation is dead
        self._session: int | None = None
        self._next_k: int | None = None
        self._send_latched = False

    # ----- what subclasses provide ------------------------------------------------------------
    @abstractmethod
    def sample(self, t: float) -> list[Reading]:
        """The readings captured at scene time t (seconds); a pure function of t."""

    def latched(self) -> list[Reading]:
        """Latched readings (e.g. intrinsics) that `read()` sends first after every open."""
        return []

    # ----- helpers ------------------------------------------------------------------------------
    def capture_ns(self, t: float) -> int:
        """Host monotonic time of scene time t."""
        return self.epoch_mono_ns + int(round(t * 1e9))

    def arrival_ns(self, k: int) -> int:
        """Host monotonic time at which capture k (scene time k / fps) reaches the host: its
        latency plus a seeded delay in [0, jitter_max_ns]. Readings carry no capture time, so the
        recorder's estimate (arrival - latency) is off by that delay, as with a real device."""
        delay = 0
        if self.jitter_max_ns:
            delay = int(np.random.default_rng(self._jitter_seed + [k & 0xFFFFFFFFFFFF]).integers(0, self.jitter_max_ns + 1))
        return self.capture_ns(k / self.fps) + self.latency_ns + delay

    @property
    def unplugged(self) -> bool:
        return self._unplug_event.is_set()

    def unplug(self) -> None:
        with self._lock:
            self._generation += 1
            self._unplug_event.set()

    def replug(self) -> None:
        with self._lock:
            self._unplug_event.clear()

    def _check(self) -> None:
        with self._lock:
            if self._unplug_event.is_set():
                raise DeviceError(f"{self.name}: device unplugged")
            if self._session != self._generation:
                raise DeviceError(f"{self.name}: device not open (or unplugged since it was opened)")

    # ----- Device -------------------------------------------------------------------------------
    def open(self) -> None:
        with self._lock:
            if self._unplug_event.is_set():
                raise DeviceError(f"{self.name}: device unplugged")
            self._session = self._generation
        self._next_k = None
        self._send_latched = True

    def close(self) -> None:
        self._session = None

    def read(self) -> list[Reading]:
        self._check()
        now = self.clock.mono_ns()
        since_epoch = now - self.epoch_mono_ns
        if self._next_k is None:  # the first capture after opening
            k = max(0, math.ceil(since_epoch * self.fps / 1e9))
        else:
            k = self._next_k
            if now - (self.capture_ns(k / self.fps) + self.latency_ns) > self.queue_frames * 1e9 / self.fps:
                # The queue overflowed: only the newest `queue_frames` arrived frames are still there.
                newest = math.floor((since_epoch - self.latency_ns) * self.fps / 1e9)
                k = max(k, newest - self.queue_frames + 1)
        t = k / self.fps
        readings = self.sample(t)  # computed while "in transit", so heavy renders do not delay it
        if self._send_latched:
            readings = self.latched() + readings
        self.clock.wait_until(self.arrival_ns(k), self._unplug_event)
        self._check()
        self._next_k = k + 1
        self._send_latched = False
        return readings


class SimTrackingCamera(SimDevice):
    """The camera watching the wrist cubes of `sides`, with ground truth for each cube.

    Frames are delivered as the mounted camera gives them: the rendered view turned by the
    configured `rotation` (see :func:`mounted`). The intrinsics published on /tracking/calibration,
    and the ground-truth poses in frame "tracking_camera", refer to the unrotated sensor image
    (width x height = `resolution`); a consumer turns a frame back by `rotation` before using them.

    Stereo (`stereo:`, e.g. a ZED Mini at 2560x720): each eye is half the frame wide. The left eye
    renders as a mono camera of that size; the right one the same scene with every cube moved into
    its frame (x_right = R x_left + t) through its own intrinsics, noise and blur; the frame is
    left|right. The background is one texture in both eyes (a backdrop at infinity). Both
    calibrations come from stereo_pair, as the real camera's; ground truth stays in the left eye's
    frame. Mounting rotations are refused with stereo.
    """

    def __init__(self, config: TrackingCameraConfig, world: SimWorld, epoch_mono_ns: int, sides: Sequence[str],
                 clock: Clock | None = None) -> None:
        super().__init__(config, world, epoch_mono_ns, clock)
        self.config: TrackingCameraConfig = config
        missing = [s for s in sides if s not in world.sides]
        if missing:
            raise ValueError(f"{self.name}: the world has no {missing} hand (sides: {world.sides})")
        self.sides = tuple(sides)
        self._half_exposure_s = 0.5e-3 * float(config.exposure_ms)
        self._cubes = {s: wrist_cube(s) for s in self.sides}
        self._forced_occlusion: dict[str, bool] = {}
        self.right_renderer: TrackingRenderer | None = None
        self.right_calibration: CameraIntrinsics | None = None
        if config.stereo is not None:
            self._init_stereo(config, world)
            return
        width, height = config.resolution
        if config.intrinsics is None:
            K = default_camera_matrix(width, height)
        else:
            i = config.intrinsics
            K = np.array([[i.fx, 0.0, i.cx], [0.0, i.fy, i.cy], [0.0, 0.0, 1.0]])
            if any(abs(d) > 0 for d in i.distortion):
                log.warning("%s: the simulated camera renders without distortion; ignoring %s", self.name, i.distortion)
        K.setflags(write=False)
        self.K = K
        self.renderer = self._renderer(width, height, K)
        self._calibration = CameraIntrinsics(
            width=width, height=height, K=K, D=(0.0, 0.0, 0.0, 0.0, 0.0), frame_id=topics.TRACKING_FRAME
        )

    def _renderer(self, width: int, height: int, K: np.ndarray) -> TrackingRenderer:
        c = self.config
        return TrackingRenderer(width, height, K, seed=self.world.config.seed,
                                blur_px=c.optical_blur_px, noise_sigma=c.noise_sigma)

    def _init_stereo(self, config: TrackingCameraConfig, world: SimWorld) -> None:
        if config.rotation != 0:
            raise ValueError(f"{self.name}: a stereo camera cannot be mounted rotated (rotation "
                             f"{config.rotation}): its eyes would no longer be side by side; use rotation 0")
        width, height = config.resolution
        if width % 2:
            raise ValueError(f"{self.name}: a side-by-side frame {width} pixels wide does not split into two eyes")
        eye_w = width // 2
        default = default_camera_matrix(eye_w, height)
        left, right = stereo_pair(config, default_K=default)
        if any(abs(d) > 0 for d in (*left.D, *right.D)):
            log.warning("%s: the simulated camera renders without distortion; publishing none", self.name)
            left, right = stereo_pair(config, default_K=default, undistorted=True)
        self._calibration, self.right_calibration = left, right
        self._R_rl, self._t_rl = extrinsics(left, right)  # what the published calibrations say is what is drawn
        self.K = np.array(left.K, np.float64)
        self.K.setflags(write=False)
        self.renderer = self._renderer(eye_w, height, self.K)
        self.right_renderer = self._renderer(eye_w, height, np.array(right.K, np.float64))

    def occlude(self, side: str, occluded: bool | None) -> None:
        """Force the occluder in front of a cube on (True) or off (False), or back to the scene (None).

        A knob for tests and demos, like unplugging a cable; while it is set, frames are no longer a
        pure function of scene time. Safe to call from any thread.
        """
        if side not in self.sides:
            raise ValueError(f"{self.name}: no {side} cube in view (sides: {self.sides})")
        forced = dict(self._forced_occlusion)
        if occluded is None:
            forced.pop(side, None)
        else:
            forced[side] = bool(occluded)
        self._forced_occlusion = forced  # replaced whole: readers see the old or the new dict

    def topics(self) -> list[TopicInfo]:
        out = [
            TopicInfo(topics.TRACKING_IMAGE, JpegImage, self.fps),
            TopicInfo(topics.TRACKING_CALIBRATION, CameraIntrinsics, 0.0),
        ]
        if self.right_calibration is not None:
            out.append(TopicInfo(topics.TRACKING_CALIBRATION_RIGHT, CameraIntrinsics, 0.0))
        for s in self.sides:
            out.append(TopicInfo(topics.sim_wrist_pose(s), Pose, self.fps))
            out.append(TopicInfo(topics.sim_cube_visibility(s), JsonRecord, self.fps))
        return out

    def latched(self) -> list[Reading]:
        out = [Reading(topics.TRACKING_CALIBRATION, self._calibration, latched=True)]
        if self.right_calibration is not None:
            out.append(Reading(topics.TRACKING_CALIBRATION_RIGHT, self.right_calibration, latched=True))
        return out

    def describe(self) -> dict:
        if self.right_calibration is None:
            return {}
        return {"stereo": self.config.stereo.layout,
                "baseline_m": round(baseline_m(self._calibration, self.right_calibration), 6)}

    def _to_right(self, R: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A pose in the left eye's frame -> the same pose in the right eye's."""
        return self._R_rl @ R, self._R_rl @ p + self._t_rl

    def render(self, t: float) -> tuple[np.ndarray, list[dict]]:
        """The unrotated frame at scene time t (stereo: left|right) and the per-side visibility records."""
        w = self.world
        forced = self._forced_occlusion
        e = self._half_exposure_s  # the shutter is open from t - e to t + e: motion blur
        views = [
            CubeView(self._cubes[s], *w.cube_in_camera(s, t), forced.get(s, w.occluded(s, t)),
                     (w.cube_in_camera(s, t - e), w.cube_in_camera(s, t + e)) if e > 0 else None)
            for s in self.sides
        ]
        key = int(round(t * self.fps))
        frame, seen = self.renderer.render(views, noise_key=key)
        if self.right_renderer is None:
            records = [
                {"visible": sn.visible, "occluded": v.occluded, "in_view": sn.in_view, "faces": list(sn.faces)}
                for v, sn in zip(views, seen)
            ]
            return frame, records
        right_views = [
            CubeView(v.cube, *self._to_right(v.R, v.p), v.occluded,
                     None if v.shutter is None else tuple(self._to_right(R, p) for R, p in v.shutter))
            for v in views
        ]
        right, seen_right = self.right_renderer.render(right_views, noise_key=key + _RIGHT_NOISE_KEY)
        # Seen in either eye counts as seen; what each eye shows is kept beside it.
        records = [
            {"visible": sl.visible or sr.visible, "occluded": v.occluded, "in_view": sl.in_view or sr.in_view,
             "faces": sorted(set(sl.faces) | set(sr.faces)), "faces_left": list(sl.faces), "faces_right": list(sr.faces)}
            for v, sl, sr in zip(views, seen, seen_right)
        ]
        return np.hstack([frame, right]), records

    def sample(self, t: float) -> list[Reading]:
        frame, records = self.render(t)
        data = encode_jpeg(mounted(frame, self.config.rotation), self.config.jpeg_quality)
        truth_ns = self.capture_ns(t)
        out = [Reading(topics.TRACKING_IMAGE, JpegImage(data, topics.TRACKING_FRAME))]
        for s, rec in zip(self.sides, records):
            R, p = self.world.wrist_in_camera(s, t)
            out.append(Reading(topics.sim_wrist_pose(s), _pose(R, p, topics.TRACKING_FRAME), truth_ns))
            out.append(Reading(topics.sim_cube_visibility(s), JsonRecord(rec), truth_ns))
        return out


class SimGlove(SimDevice):
    """A glove streaming the 25-node skeleton (contract.skeleton) with ~1 mm measurement noise."""

    NOISE_M = 0.001

    def __init__(self, config: GloveConfig, world: SimWorld, epoch_mono_ns: int, clock: Clock | None = None) -> None:
        super().__init__(config, world, epoch_mono_ns, clock)
        self.config: GloveConfig = config
        self.side = config.side
        world.grasp(self.side, 0.0)  # fail now, not in the device thread, if the world lacks the side
        self._frame = topics.wrist_frame(self.side)

    def topics(self) -> list[TopicInfo]:
        return [
            TopicInfo(topics.glove_skeleton(self.side), Skeleton, self.fps),
            TopicInfo(topics.sim_glove_keypoints(self.side), Skeleton, self.fps),
        ]

    def sample(self, t: float) -> list[Reading]:
        pos, quat = hand_skeleton(self.world.grasp(self.side, t), self.side, self.world.grasp_kind(self.side, t))
        # Noise seeded by the capture instant, so sample(t) stays a pure function of t.
        key = int(round(t * 1e6))
        seed = int(self.world.config.seed) & 0xFFFFFFFF
        rng = np.random.default_rng([seed, _SIDE_SEED[self.side], 7, key & 0xFFFFFFFFFFFF])
        noisy = pos + rng.normal(0.0, self.NOISE_M, pos.shape)
        noisy[0] = 0.0  # the hand root is the frame's origin by definition
        truth = Skeleton(pos.copy(), quat.copy(), self._frame)
        return [
            Reading(topics.glove_skeleton(self.side), Skeleton(noisy, quat.copy(), self._frame)),
            Reading(topics.sim_glove_keypoints(self.side), truth, self.capture_ns(t)),
        ]


class SimPalmCamera(SimDevice):
    """A palm camera: MJPG-like JPEG frames that move with the wrist and show the closing fingers.

    Frames are rendered at `resolution` and delivered turned by `rotation` (see :func:`mounted`).
    """

    def __init__(self, config: PalmCameraConfig, world: SimWorld, epoch_mono_ns: int, clock: Clock | None = None) -> None:
        super().__init__(config, world, epoch_mono_ns, clock)
        self.config: PalmCameraConfig = config
        self.side, self.role = config.side, config.role
        world.grasp(self.side, 0.0)
        width, height = config.resolution
        seed = (int(world.config.seed) * 31 + _SIDE_SEED[self.side]) * 7 + (1 if self.role == "thumb" else 2)
        # The thumb camera sees the fingers come in from the far side of the palm, the pinky one
        # from the other, mirrored between the hands.
        self.renderer = PalmRenderer(width, height, seed, from_right=(self.role == "thumb") == (self.side == "right"))
        self._topic = topics.palm_image(self.side, self.role)
        self._frame = topics.palm_frame(self.side, self.role)

    def topics(self) -> list[TopicInfo]:
        return [TopicInfo(self._topic, JpegImage, self.fps)]

    def sample(self, t: float) -> list[Reading]:
        R, p = self.world.wrist_in_camera(self.side, t)
        frame = self.renderer.render(R, p, self.world.grasp(self.side, t))
        data = encode_jpeg(mounted(frame, self.config.rotation), self.config.jpeg_quality)
        return [Reading(self._topic, JpegImage(data, self._frame))]


class SimRobot(SimDevice):
    """A teleoperated arm and hand: end-effector pose in "robot_base" and hand joint positions."""

    def __init__(self, config: RobotConfig, world: SimWorld, epoch_mono_ns: int, clock: Clock | None = None) -> None:
        super().__init__(config, world, epoch_mono_ns, clock)
        self.config: RobotConfig = config
        self.side = config.side
        world.grasp(self.side, 0.0)
        self.joints = hand_joints(config.hand, self.side)
        self.joint_names = tuple(j.name for j in self.joints)

    def topics(self) -> list[TopicInfo]:
        return [
            TopicInfo(topics.robot_ee_pose(self.side), Pose, self.fps),
            TopicInfo(topics.robot_hand_joints(self.side), JointPositions, self.fps),
        ]

    def sample(self, t: float) -> list[Reading]:
        R, p = self.world.ee_in_base(self.side, t)
        g = self.world.grasp(self.side, t)
        q = np.array([j.grasp_angle(g) for j in self.joints])
        return [
            Reading(topics.robot_ee_pose(self.side), _pose(R, p, topics.ROBOT_BASE_FRAME)),
            Reading(topics.robot_hand_joints(self.side), JointPositions(self.joint_names, q)),
        ]


def _world(ctx: DeviceContext) -> SimWorld:
    if ctx.world is None:
        raise ValueError("simulated devices need the rig's SimWorld in their DeviceContext")
    return ctx.world


@DRIVERS.sim(TrackingCameraConfig)
def _sim_tracking_camera(cfg: TrackingCameraConfig, ctx: DeviceContext) -> SimDevice:
    return SimTrackingCamera(cfg, _world(ctx), ctx.epoch_mono_ns, ctx.sides, ctx.clock)


@DRIVERS.sim(GloveConfig)
def _sim_glove(cfg: GloveConfig, ctx: DeviceContext) -> SimDevice:
    return SimGlove(cfg, _world(ctx), ctx.epoch_mono_ns, ctx.clock)


@DRIVERS.sim(PalmCameraConfig)
def _sim_palm_camera(cfg: PalmCameraConfig, ctx: DeviceContext) -> SimDevice:
    return SimPalmCamera(cfg, _world(ctx), ctx.epoch_mono_ns, ctx.clock)


@DRIVERS.sim(RobotConfig)
def _sim_robot(cfg: RobotConfig, ctx: DeviceContext) -> SimDevice:
    return SimRobot(cfg, _world(ctx), ctx.epoch_mono_ns, ctx.clock)
