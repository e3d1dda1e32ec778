"""The rig config: which devices a recording machine has and how it records (configs/*.yaml)."""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from app.yamlconfig import ConfigValueError, load_yaml_dataclass
from devices.config import (
    GloveConfig,
    PalmCameraConfig,
    RobotConfig,
    SimulationConfig,
    TrackingCameraConfig,
)

__all__ = [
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
        if self.min_free_gb_to_start < 0:
            raise ConfigValueError("min_free_gb_to_start", "must be >= 0")
        if self.min_free_gb_while_recording < 0:
            raise ConfigValueError("min_free_gb_while_recording", "must be >= 0")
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

    def validate(self) -> None:
        if self.debounce_ms < 0:
            raise ConfigValueError("debounce_ms", "must be >= 0")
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

    def validate(self) -> None:
        for name in ("queue_seconds", "chunk_seconds", "fsync_seconds"):
            if getattr(self, name) <= 0:
                raise ConfigValueError(name, "must be > 0")
        # A chunk is written when full and then fsynced; on power loss at most 1 s may be lost.
        if self.chunk_seconds + self.fsync_seconds > 1.0:
            raise ConfigValueError(
                "fsync_seconds",
                f"chunk_seconds + fsync_seconds must be <= 1.0 (at most 1 s of data may be lost on "
                f"power loss), got {self.chunk_seconds:g} + {self.fsync_seconds:g}",
            )


RigDeviceConfig = PalmCameraConfig | GloveConfig | TrackingCameraConfig | RobotConfig


@dataclass(kw_only=True)
class RigConfig:
    rig: RigInfo
    data_root: Path  # see load_rig_config for how a relative path is read
    session: SessionChoices
    episodes_target_per_location: int = 100  # the GUI shows progress towards it
    disk: DiskConfig = field(default_factory=DiskConfig)
    triggers: TriggerConfig = field(default_factory=TriggerConfig)
    recorder: RecorderTuning = field(default_factory=RecorderTuning)
    simulation: SimulationConfig = field(default_factory=SimulationConfig)
    devices: list[RigDeviceConfig]

    @property
    def sides(self) -> list[str]:
        return sorted({side for d in self.devices if (side := getattr(d, "side", None))})

    def validate(self) -> None:
        if self.episodes_target_per_location < 1:
            raise ConfigValueError("episodes_target_per_location", "must be >= 1")
        for name in ("occlusion_share", "out_of_view_share"):
            if not 0.0 <= getattr(self.simulation, name) <= 1.0:
                raise ConfigValueError(f"simulation.{name}", "must be between 0 and 1")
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
            if not d.fps > 0:
                raise ConfigValueError(f"{at}.fps", "must be > 0")
            if d.latency_ms < 0:
                raise ConfigValueError(f"{at}.latency_ms", "must be >= 0")
            if isinstance(d, (PalmCameraConfig, TrackingCameraConfig)):
                if min(d.resolution) <= 0:
                    raise ConfigValueError(f"{at}.resolution", "width and height must be > 0")
                if not 1 <= d.jpeg_quality <= 100:
                    raise ConfigValueError(f"{at}.jpeg_quality", "must be between 1 and 100")
            if isinstance(d, TrackingCameraConfig) and d.intrinsics is not None:
                if d.intrinsics.fx <= 0 or d.intrinsics.fy <= 0:
                    raise ConfigValueError(f"{at}.intrinsics", "fx and fy must be > 0")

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
    """Load and check a rig config; raises app.yamlconfig.ConfigError with a one-line message.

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
    return config
