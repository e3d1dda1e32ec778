"""Configuration dataclasses, one per device kind (validated from the rig YAML by app.config)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

Side = Literal["left", "right"]


@dataclass(kw_only=True)
class DeviceConfig:
    """Fields every device has. `simulated: true` selects the simulated twin."""

    name: str
    simulated: bool = False
    fps: float
    latency_ms: float = 0.0


@dataclass(kw_only=True)
class CameraSettings:
    """V4L2 controls applied at open (None: leave the camera's own setting)."""

    exposure_us: float | None = None  # manual exposure time, microseconds (turns auto exposure off)
    gain: float | None = None  # sensor gain, in the camera's own units


@dataclass(kw_only=True)
class PalmCameraConfig(DeviceConfig):
    """A palm camera delivering MJPG (two per hand: thumb and pinky)."""

    kind: Literal["palm_camera"] = "palm_camera"
    side: Side
    role: Literal["thumb", "pinky"]
    # A stable identity: /dev/v4l/by-id/..., /dev/v4l/by-path/..., or "serial:<USB serial>". Never a
    # bare /dev/videoN (numbers change between boots). A video file or image pattern replays a recording.
    port: str | None = None
    resolution: tuple[int, int] = (320, 240)
    fps: float = 60.0
    rotation: Literal[0, 90, 180, 270] = 0  # how the camera is mounted; frames are stored as delivered
    jpeg_quality: int = 85  # simulated twin, and frames a real camera does not give as JPEG (YUYV, files)
    latency_ms: float = 30.0  # used only when the driver gives no buffer timestamp
    controls: CameraSettings = field(default_factory=CameraSettings)


@dataclass(kw_only=True)
class GloveConfig(DeviceConfig):
    """A motion-capture glove streaming the 25-node raw skeleton (see contract.skeleton)."""

    kind: Literal["glove"] = "glove"
    side: Side
    # manus: the Manus SDK bridge's ZMQ PUSH stream (`address`); serial: our framed serial protocol
    # on `port` (docs/devices/serial.md).
    driver: Literal["manus", "serial"] = "manus"
    address: str = "tcp://localhost:8000"  # where the Manus bridge pushes (we connect a PULL socket)
    port: str | None = None  # serial port (driver: serial), a stable /dev/serial/by-id/... path
    serial: str | None = None  # the glove's serial id (Manus messages name their glove by it)
    baudrate: int = 921600
    # How the Manus bridge's skeleton maps onto ours (docs/devices/manus.md): its axes as ours, its
    # node order, and whether node 0 is the origin or a moving hand root. The defaults are deduced
    # from the DexWild bridge; the first day with the gloves confirms them.
    manus_axes: str = "z,-x,y"
    manus_nodes: Literal["integrated", "thumb_first"] = "integrated"
    manus_root: Literal["translate", "hand"] = "translate"
    fps: float = 120.0
    latency_ms: float = 5.0


@dataclass(kw_only=True)
class IntrinsicsConfig:
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 0.0])


@dataclass(kw_only=True)
class StereoConfig:
    """A stereo tracking camera delivering both eyes side by side (left|right) in one frame, e.g. a
    ZED Mini at 2560x720. The device's `resolution` is the whole frame; each eye is half as wide.
    The left eye's intrinsics are the device's `intrinsics`; poses are in the left eye's frame."""

    layout: Literal["side_by_side"] = "side_by_side"
    # The vendor's factory calibration (a ZED SN<serial>.conf INI file); when given it replaces the
    # device's intrinsics and the fields below (devices/stereo_calibration.py reads it).
    calibration_file: str | None = None
    right_intrinsics: IntrinsicsConfig | None = None  # None with no file: the simulated default
    # Extrinsics, right eye from left eye: x_right = R(rotation) @ x_left + translation. rotation is
    # a Rodrigues vector (radians), translation in metres; the default is a ZED Mini's 63 mm baseline.
    rotation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    translation: list[float] = field(default_factory=lambda: [-0.063, 0.0, 0.0])


@dataclass(kw_only=True)
class TrackingCameraConfig(DeviceConfig):
    """The camera that watches the wrist cube(s)."""

    kind: Literal["tracking_camera"] = "tracking_camera"
    port: str | None = None  # as for palm cameras: a stable identity, or a file to replay
    serial: str | None = None
    resolution: tuple[int, int] = (1280, 720)
    fps: float = 60.0
    rotation: Literal[0, 90, 180, 270] = 0
    jpeg_quality: int = 90  # simulated twin, and frames a real camera does not give as JPEG (a ZED: YUYV)
    intrinsics: IntrinsicsConfig | None = None  # None: simulated default (fx = fy = 0.7 * width)
    stereo: StereoConfig | None = None  # None: a mono camera
    latency_ms: float = 40.0  # used only when the driver gives no buffer timestamp
    controls: CameraSettings = field(default_factory=CameraSettings)
    # Simulated twin only: what makes a real UVC camera's frames harder than a clean render. The
    # defaults are about a webcam's at 720p: slightly soft optics, visible sensor noise, and a few
    # milliseconds of exposure (indoor light) that smear a moving cube.
    optical_blur_px: float = 0.7  # Gaussian sigma of the lens blur, pixels (0: sharp)
    noise_sigma: float = 2.0  # sensor noise, standard deviation in grey levels (0: none)
    exposure_ms: float = 4.0  # shutter open time centred on the capture instant: motion blur (0: none)


@dataclass(kw_only=True)
class RobotConfig(DeviceConfig):
    """Arm end-effector pose and hand joints of a teleoperated robot (embodiment `robot`)."""

    kind: Literal["robot"] = "robot"
    side: Side
    hand: Literal["leap_v1", "leap_v2"] = "leap_v2"
    # The teleoperation controller's robot-state stream (ZMQ PUSH; docs/devices/robot_state.md).
    address: str = "tcp://localhost:8010"
    fps: float = 30.0
    latency_ms: float = 10.0


AnyDeviceConfig = PalmCameraConfig | GloveConfig | TrackingCameraConfig | RobotConfig
DEVICE_KINDS: dict[str, type] = {
    "palm_camera": PalmCameraConfig,
    "glove": GloveConfig,
    "tracking_camera": TrackingCameraConfig,
    "robot": RobotConfig,
}


@dataclass(kw_only=True)
class SimulationConfig:
    """How the simulated twins behave (ignored by real devices)."""

    seed: int = 0
    occlusion_share: float = 0.08  # share of time the wrist cube is hidden behind an occluder
    out_of_view_share: float = 0.03  # share of time the wrist leaves the tracking camera's view
    # Depth range (m, along the tracking camera's axis) of the wrist cube's reach targets; the
    # reaches between them stay inside it. Tests and benchmarks narrow it to one distance band.
    cube_depth_m: tuple[float, float] = (0.4, 1.3)
    pacing: Literal["realtime", "fast"] = "realtime"
    # Each reading of a simulated device (truth excepted) reaches the host its configured latency
    # plus a delay drawn uniformly from [0, this] (capped at half a frame period, so the order of a
    # device's readings holds), as USB transfer and scheduling delay a real one; the recorder's
    # capture estimate (receipt - latency) lands that much after the true capture. 4 ms spans the
    # 0.1-3.7 ms seen in real-time recordings. 0: exact stamps.
    timestamp_jitter_ms: float = 4.0
