"""The rig config: which devices a recording machine has and how it records (configs/*.yaml)."""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from yamlconfig import ConfigError, ConfigValueError, field_line, load_yaml_dataclass
from devices.real import parse_port
from devices.config import (
    AnyDeviceConfig,
    GloveConfig,
    IntrinsicsConfig,
    PalmCameraConfig,
    RobotConfig,
    SimulationConfig,
    TrackingCameraConfig,
)
from uploader.config import UploadConfig
from devices.stereo_calibration import BASELINE_MM, MAX_ROTATION_RAD, StereoCalibrationError, stereo_pair

__all__ = [
    "BOUNDS",
    "DiskConfig",
    "RecorderTuning",
    "RigConfig",
    "RigInfo",
    "SessionChoices",
    "TriggerConfig",
    "load_rig_config",
]

TriggerAction = Literal["toggle", "start", "stop", "delete_last", "quit"]

# pynput's `Key` names (pynput itself is only imported by the keyboard listener, not here).
PYNPUT_KEY_NAMES = frozenset(
    "alt alt_l alt_r alt_gr backspace caps_lock cmd cmd_l cmd_r ctrl ctrl_l ctrl_r delete down end "
    "enter esc home left page_down page_up right shift shift_l shift_r space tab up insert menu "
    "num_lock pause print_screen scroll_lock media_play_pause media_volume_mute media_volume_down "
    "media_volume_up media_previous media_next".split()
    + [f"f{i}" for i in range(1, 21)]
)

# Presenter clickers and foot pedals send page_down/page_up or enter; a keyboard works too.
DEFAULT_TRIGGER_KEYS: dict[str, TriggerAction] = {
    "space": "toggle",
    "page_down": "toggle",
    "enter": "toggle",
    "page_up": "delete_last",
    "d": "delete_last",
    "q": "quit",
}


@dataclass(frozen=True)
class Bound:
    """An inclusive range [lo, hi] for a number in the rig config."""

    lo: float
    hi: float

    def check(self, field_path: str, value: float) -> None:
        if not self.lo <= value <= self.hi:  # also refuses NaN from code that bypassed the loader
            raise ConfigValueError(field_path, f"{self.describe()}, got {_num(value)}")

    def describe(self) -> str:
        return f"must be between {_num(self.lo)} and {_num(self.hi)}"


# Every number in the rig config, by field name. Values outside pass the type checks but crash or
# misbehave far from the file (1e-300 fps overflows a frame period, 320000 x 240000 allocates
# 230 GB, a 23-digit seed overflows the RNG), so each gets a range a lab would find sane. Lower
# bounds of rates and durations are small but positive, since their inverse or x1e9 must stay finite.
BOUNDS: dict[str, Bound] = {
    # devices
    "fps": Bound(0.1, 1000),  # Hz
    "latency_ms": Bound(0, 5000),
    "resolution": Bound(1, 8192),  # width and height each (pixels); see also MAX_PIXELS
    "jpeg_quality": Bound(1, 100),
    "baudrate": Bound(300, 20_000_000),
    "fx": Bound(1, 1e5),  # focal lengths, pixels
    "fy": Bound(1, 1e5),
    "cx": Bound(0, 1e5),  # principal point, pixels
    "cy": Bound(0, 1e5),
    "distortion": Bound(-1e3, 1e3),  # each coefficient
    "optical_blur_px": Bound(0, 10),  # simulated tracking camera: lens blur sigma, pixels
    "noise_sigma": Bound(0, 50),  # simulated tracking camera: sensor noise, grey levels
    "exposure_ms": Bound(0, 100),  # simulated tracking camera: shutter time (motion blur)
    "exposure_us": Bound(1, 1_000_000),  # a real camera's manual exposure (V4L2 control)
    "gain": Bound(0, 10_000),  # a real camera's gain, in its own units (V4L2 control)
    # simulation
    "seed": Bound(0, 2**32 - 1),  # what numpy's seeding takes
    "occlusion_share": Bound(0, 1),
    "out_of_view_share": Bound(0, 1),
    "timestamp_jitter_ms": Bound(0, 1000),  # receipt delay beyond the latency (simulation)
    "cube_depth_m": Bound(0.3, 5.0),  # each end of the simulated cube's depth range (metres)
    # recorder, disk, triggers, session
    "queue_seconds": Bound(0.1, 60),
    "chunk_seconds": Bound(0.01, 1),
    "fsync_seconds": Bound(0.01, 1),
    "min_free_gb_to_start": Bound(0, 100_000),
    "min_free_gb_while_recording": Bound(0, 100_000),
    "episodes_target_per_location": Bound(1, 1_000_000),
    "debounce_ms": Bound(0, 10_000),
}
MAX_PIXELS = 40_000_000  # width * height: 40 MP, above any camera a rig carries
DISTORTION_LENGTHS = (4, 5, 8, 12, 14)  # the coefficient counts OpenCV accepts
_LENGTHS_TEXT = ", ".join(map(str, DISTORTION_LENGTHS[:-1])) + f" or {DISTORTION_LENGTHS[-1]}"
# sun_path of a Linux AF_UNIX address is 108 bytes with the terminating NUL. Defined here, not
# imported from recorder.control, since the config layer must not import the recorder.
MAX_SOCKET_PATH = 107
# The recorder binds the socket first in a private folder beside it ("<folder>/.XXXXXXXX/s", 12 bytes
# more than the folder) so that it is 0600 before anyone can connect; the folder must leave room.
SOCKET_STAGING_BYTES = 12


def _num(value: float) -> str:
    """A number for a one-line message: 60 for 60.0, 1e+308 as Python writes it, long ints cut."""
    if isinstance(value, float) and math.isfinite(value) and value.is_integer() and abs(value) < 1e15:
        value = int(value)
    text = repr(value)
    return text if len(text) <= 30 else text[:27] + "..."


def _check_bounds(obj: object, names: tuple[str, ...], prefix: str = "") -> None:
    for name in names:
        BOUNDS[name].check(prefix + name, getattr(obj, name))


def _validate_intrinsics(intr: IntrinsicsConfig, at: str) -> None:
    _check_bounds(intr, ("fx", "fy", "cx", "cy"), at)
    if len(intr.distortion) not in DISTORTION_LENGTHS:
        raise ConfigValueError(
            f"{at}distortion", f"needs {_LENGTHS_TEXT} coefficients (as OpenCV), got {len(intr.distortion)}"
        )
    for k, value in enumerate(intr.distortion):
        BOUNDS["distortion"].check(f"{at}distortion[{k}]", value)


def _validate_stereo(d: TrackingCameraConfig, at: str) -> None:
    """A stereo tracking camera's own checks (its ZED file is read by load_rig_config, once the
    path is resolved)."""
    stereo = d.stereo
    assert stereo is not None
    if d.rotation != 0:
        raise ConfigValueError(f"{at}.rotation", f"a stereo camera must be mounted with rotation 0 (its eyes side "
                                                 f"by side), got {d.rotation}")
    if d.resolution[0] % 2:
        raise ConfigValueError(f"{at}.resolution", f"a side-by-side stereo frame has an even width (two eyes), "
                                                   f"got {d.resolution[0]}")
    if stereo.calibration_file is not None:
        if not stereo.calibration_file.strip():
            raise ConfigValueError(f"{at}.stereo.calibration_file", "is empty: name the ZED SN<serial>.conf file")
        for given, what in ((d.intrinsics, "intrinsics"), (stereo.right_intrinsics, "stereo.right_intrinsics")):
            if given is not None:
                raise ConfigValueError(f"{at}.stereo.calibration_file", f"gives both eyes' intrinsics: remove {what} "
                                                                        "(or calibration_file)")
    if stereo.right_intrinsics is not None:
        _validate_intrinsics(stereo.right_intrinsics, f"{at}.stereo.right_intrinsics.")
    for name in ("rotation", "translation"):
        if len(getattr(stereo, name)) != 3:
            raise ConfigValueError(f"{at}.stereo.{name}", f"needs 3 numbers (x, y, z), got {len(getattr(stereo, name))}")
    for k, r in enumerate(stereo.rotation):
        if not abs(r) < MAX_ROTATION_RAD:
            raise ConfigValueError(f"{at}.stereo.rotation[{k}]", f"must be between -{MAX_ROTATION_RAD:g} and "
                                                                 f"{MAX_ROTATION_RAD:g} rad (a Rodrigues vector), got {_num(r)}")
    baseline_mm = 1000.0 * math.sqrt(sum(v * v for v in stereo.translation))
    if not BASELINE_MM[0] <= baseline_mm <= BASELINE_MM[1]:
        raise ConfigValueError(f"{at}.stereo.translation", f"gives a {baseline_mm:.4g} mm baseline: must be between "
                               f"{BASELINE_MM[0] / 1000:g} and {BASELINE_MM[1] / 1000:g} m (metres, right eye from left)")


@dataclass(kw_only=True)
class RigInfo:
    id: str  # part of every episode id, so it must be safe in file names
    embodiment: Literal["human", "robot"] = "human"

    def validate(self) -> None:
        if not re.fullmatch(r"[A-Za-z0-9_-]+", self.id):
            raise ConfigValueError("id", f"use only letters, digits, '_' and '-', got {self.id!r}")


@dataclass(kw_only=True)
class SessionChoices:
    """What the collector picks from at session start; the first entry of each list is the default."""

    collectors: list[str]
    locations: list[str]
    tasks: list[str]

    def validate(self) -> None:
        for name in ("collectors", "locations", "tasks"):
            values: list[str] = getattr(self, name)
            if not values:
                raise ConfigValueError(name, "needs at least one entry")
            for i, value in enumerate(values):
                if not value.strip():
                    raise ConfigValueError(f"{name}[{i}]", "must not be empty")
                if values.index(value) != i:
                    raise ConfigValueError(f"{name}[{i}]", f"duplicate entry {value!r}")


@dataclass(kw_only=True)
class DiskConfig:
    min_free_gb_to_start: float = 2.0  # refuse to start an episode below this
    min_free_gb_while_recording: float = 1.0  # stop the running episode below this

    def validate(self) -> None:
        _check_bounds(self, ("min_free_gb_to_start", "min_free_gb_while_recording"))
        if self.min_free_gb_while_recording > self.min_free_gb_to_start:
            raise ConfigValueError(
                "min_free_gb_while_recording",
                f"must be <= min_free_gb_to_start ({self.min_free_gb_to_start:g})",
            )


@dataclass(kw_only=True)
class TriggerConfig:
    debounce_ms: float = 300  # a clicker's bounce or a double press must not stop what it just started
    keys: dict[str, TriggerAction] = field(default_factory=lambda: dict(DEFAULT_TRIGGER_KEYS))
    keyboard: bool = False  # also listen to the keyboard through pynput (needs a desktop session)
    # A clicker or pedal read directly from its evdev node (/dev/input/by-id/...-event-kbd, or the
    # device's name): works without X and without window focus. None: not used.
    input_device: str | None = None

    def validate(self) -> None:
        _check_bounds(self, ("debounce_ms",))
        for key in self.keys:
            if len(key) != 1 and key not in PYNPUT_KEY_NAMES:
                at = f"keys.{key}" if key.isidentifier() else f"keys[{key!r}]"
                raise ConfigValueError(at, "not a single character nor a pynput key name (e.g. page_down)")


@dataclass(kw_only=True)
class RecorderTuning:
    queue_seconds: float = 2.0  # per-device buffer before samples are dropped (and counted)
    chunk_seconds: float = 0.25  # MCAP chunk length
    fsync_seconds: float = 0.5  # how often the episode file is flushed to disk
    compression: Literal["none", "lz4", "zstd"] = "none"  # JPEG does not compress further
    control_socket: Path | None = None  # None: <data_root>/control.sock
    # Permissions of episode files and manifests, octal ("0640": owner rw, group r). A string, since
    # YAML reads an unquoted 0640 as the number 416.
    file_mode: str = "0640"

    @property
    def file_mode_bits(self) -> int:
        return int(self.file_mode, 8)

    def validate(self) -> None:
        _check_bounds(self, ("queue_seconds", "chunk_seconds", "fsync_seconds"))
        if not re.fullmatch(r"0?[0-7]{3}", self.file_mode):
            raise ConfigValueError("file_mode", f'must be an octal permission like "0640", got {self.file_mode!r}')
        if self.file_mode_bits & 0o600 != 0o600:  # the recorder rewrites its own manifests
            raise ConfigValueError(
                "file_mode", f"must let the owner read and write (6 as first digit), got {self.file_mode!r}"
            )
        # A chunk is written when full and then fsynced; on power loss at most 1 s may be lost.
        if self.chunk_seconds + self.fsync_seconds > 1.0:
            raise ConfigValueError(
                "fsync_seconds",
                f"chunk_seconds + fsync_seconds must be <= 1.0 (at most 1 s of data may be lost on "
                f"power loss), got {self.chunk_seconds:g} + {self.fsync_seconds:g}",
            )


@dataclass(kw_only=True)
class RigConfig:
    rig: RigInfo
    data_root: Path  # see load_rig_config for how a relative path is read
    # False: data_root's parent folder must already exist (the recorder checks at start), so an
    # unmounted data disk is an error instead of silently recording onto the system disk.
    create_data_root: bool = False
    session: SessionChoices
    episodes_target_per_location: int = 100  # the GUI shows progress towards it
    disk: DiskConfig = field(default_factory=DiskConfig)
    triggers: TriggerConfig = field(default_factory=TriggerConfig)
    recorder: RecorderTuning = field(default_factory=RecorderTuning)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    devices: list[AnyDeviceConfig]  # told apart by `kind` (devices/config.py)
    upload: UploadConfig | None = None  # the uploader (docs/UPLOAD.md, "Client"); None: not configured

    @property
    def sides(self) -> list[str]:
        return sorted({side for d in self.devices if (side := getattr(d, "side", None))})

    def validate(self) -> None:
        _check_bounds(self, ("episodes_target_per_location",))
        # SimulationConfig lives in devices/, which must not import app (nor its ConfigValueError).
        _check_bounds(self.simulation, ("seed", "occlusion_share", "out_of_view_share", "timestamp_jitter_ms"),
                      "simulation.")
        depth = self.simulation.cube_depth_m
        for k, value in enumerate(depth):
            BOUNDS["cube_depth_m"].check(f"simulation.cube_depth_m[{k}]", value)
        if depth[0] > depth[1]:
            raise ConfigValueError("simulation.cube_depth_m",
                                   f"near end {_num(depth[0])} is beyond the far end {_num(depth[1])}")
        if not self.devices:
            raise ConfigValueError("devices", "needs at least one device")
        self._validate_device_values()
        self._validate_device_set()

    def _validate_device_values(self) -> None:
        first_index: dict[str, int] = {}
        for i, d in enumerate(self.devices):
            at = f"devices[{i}]"
            if d.name in first_index:
                raise ConfigValueError(
                    f"{at}.name", f"duplicate device name {d.name!r} (also devices[{first_index[d.name]}])"
                )
            first_index[d.name] = i
            # Checked here, not in devices/config.py: devices must not import app.
            _check_bounds(d, ("fps", "latency_ms"), f"{at}.")
            if isinstance(d, GloveConfig):
                _check_bounds(d, ("baudrate",), f"{at}.")
                if not d.simulated and d.driver == "serial" and not d.port:
                    raise ConfigValueError(f"{at}.port", "driver serial needs a port (a /dev/serial/by-id/... "
                                                         "path or a pyserial URL)")
            if isinstance(d, (PalmCameraConfig, TrackingCameraConfig)):
                self._validate_image(d, at)
            if isinstance(d, TrackingCameraConfig):
                _check_bounds(d, ("optical_blur_px", "noise_sigma", "exposure_ms"), f"{at}.")
            if isinstance(d, TrackingCameraConfig) and d.intrinsics is not None:
                _validate_intrinsics(d.intrinsics, f"{at}.intrinsics.")
            if isinstance(d, TrackingCameraConfig) and d.stereo is not None:
                _validate_stereo(d, at)

    @staticmethod
    def _validate_image(d: PalmCameraConfig | TrackingCameraConfig, at: str) -> None:
        if not d.simulated and d.port is not None:  # a missing port shows in the device's health
            try:
                parse_port(d.port)
            except ValueError as e:
                raise ConfigValueError(f"{at}.port", str(e)) from None
        for name in ("exposure_us", "gain"):
            value = getattr(d.controls, name)
            if value is not None:
                BOUNDS[name].check(f"{at}.controls.{name}", value)
        bound = BOUNDS["resolution"]
        for what, value in zip(("width", "height"), d.resolution):
            if not bound.lo <= value <= bound.hi:
                raise ConfigValueError(f"{at}.resolution", f"{what} {bound.describe()}, got {_num(value)}")
        width, height = d.resolution
        if width * height > MAX_PIXELS:
            raise ConfigValueError(
                f"{at}.resolution",
                f"width x height must be at most {MAX_PIXELS // 1_000_000} megapixels, got {width} x {height}",
            )
        _check_bounds(d, ("jpeg_quality",), f"{at}.")

    def _validate_device_set(self) -> None:
        def indices(kind: type) -> list[int]:
            return [i for i, d in enumerate(self.devices) if isinstance(d, kind)]

        tracking, robots = indices(TrackingCameraConfig), indices(RobotConfig)
        if len(tracking) > 1:
            raise ConfigValueError(f"devices[{tracking[1]}].kind", "at most one tracking_camera per rig")
        if self.rig.embodiment == "human":
            if robots:
                raise ConfigValueError(
                    f"devices[{robots[0]}].kind", "a human rig has no robot devices (embodiment: robot?)"
                )
            if not tracking:
                raise ConfigValueError("devices", "a human rig needs a tracking_camera (it tracks the wrist)")
        elif not robots:
            raise ConfigValueError("devices", "a robot rig needs at least one robot device")
        # One glove / robot per side and one palm camera per (side, role): topics are named by them.
        seen: dict[tuple[str, ...], int] = {}
        for i, d in enumerate(self.devices):
            if isinstance(d, PalmCameraConfig):
                slot, what = (d.kind, d.side, d.role), f"{d.side} {d.role} palm camera"
            elif isinstance(d, (GloveConfig, RobotConfig)):
                slot, what = (d.kind, d.side), f"{d.side} {d.kind}"
            else:
                continue
            if slot in seen:
                first = f"devices[{seen[slot]}]"
                raise ConfigValueError(f"devices[{i}].side", f"a second {what} (first: {first})")
            seen[slot] = i


def load_rig_config(path: str | os.PathLike[str], data_root_override: Path | None = None) -> RigConfig:
    """Load and check a rig config; raises yamlconfig.ConfigError with a one-line message.

    Paths: `~` is expanded; a relative data_root (or control_socket) in the file is relative to the
    folder holding the config file, so a config works from any working directory. An override (from
    the command line) is relative to the working directory, as command-line paths are.
    """
    config = load_yaml_dataclass(RigConfig, path)
    config_dir = Path(path).absolute().parent

    def from_file(p: Path) -> Path:
        return Path(os.path.normpath(config_dir / p.expanduser()))

    if data_root_override is not None:
        config.data_root = Path(os.path.normpath(Path(data_root_override).expanduser().absolute()))
    else:
        config.data_root = from_file(config.data_root)
    socket = config.recorder.control_socket
    config.recorder.control_socket = from_file(socket) if socket else config.data_root / "control.sock"
    if config.upload is not None:  # its files are named relative to the config file, as data_root
        up = config.upload
        up.token_file = from_file(up.token_file)
        up.ca_file = from_file(up.ca_file) if up.ca_file else None
    for i, d in enumerate(config.devices):
        if isinstance(d, TrackingCameraConfig) and d.stereo is not None and d.stereo.calibration_file:
            _load_stereo_file(path, d, f"devices[{i}].stereo.calibration_file", from_file)
    # Checked here, once the path is resolved, so that a too-long path is one line before any device
    # starts (bind() would fail only after they did). Bytes, since sun_path holds the encoded path.
    size = len(os.fsencode(config.recorder.control_socket))
    folder_size = len(os.fsencode(config.recorder.control_socket.parent))
    if size > MAX_SOCKET_PATH or folder_size + SOCKET_STAGING_BYTES > MAX_SOCKET_PATH:
        if socket:
            line, what = field_line(path, "recorder.control_socket"), "path"
        else:  # the default, derived from data_root: point at data_root if it came from the file
            line = None if data_root_override is not None else field_line(path, "data_root")
            what = "the default <data_root>/control.sock"
        raise ConfigError(
            os.fspath(path), line, "recorder.control_socket",
            f"{what} is {size} bytes (its folder {folder_size}): Unix sockets allow {MAX_SOCKET_PATH} bytes, "
            f"and the folder at most {MAX_SOCKET_PATH - SOCKET_STAGING_BYTES}; set recorder.control_socket to a shorter path",
        )
    return config


def _load_stereo_file(path: str | os.PathLike[str], d: TrackingCameraConfig, at: str, from_file) -> None:
    """Resolve a stereo camera's ZED file against the config's folder (as data_root) and read it
    now, so that a missing or broken file is one line at load, not a disconnected camera later."""
    assert d.stereo is not None and d.stereo.calibration_file
    resolved = from_file(Path(d.stereo.calibration_file))
    if not resolved.is_file():
        raise ConfigError(os.fspath(path), field_line(path, at), at,
                          f"no such file: {resolved} (the ZED SN<serial>.conf; a relative path is relative "
                          "to this file's folder)")
    d.stereo.calibration_file = os.fspath(resolved)
    try:
        stereo_pair(d)
    except StereoCalibrationError as e:
        raise ConfigError(os.fspath(path), field_line(path, at), at, str(e)) from None
