"""Rig config loading: shipped configs load; every bad config gives one exact file:line: field line."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from app.config import RigConfig, load_rig_config
from yamlconfig import ConfigError, ConfigValueError, load_yaml_dataclass
from devices.config import GloveConfig, PalmCameraConfig, RobotConfig, TrackingCameraConfig
from tests.helpers import error_of, write

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SHIPPED = ["sim-single", "sim-stereo", "sim-bimanual", "sim-robot", "rig-single.template", "rig-bimanual.template"]

# A small valid rig; the line numbers below refer to it (line 1 is `rig:`).
BASE = """\
rig:
  id: t1
data_root: data
session:
  collectors: [a]
  locations: [Lab]
  tasks: [cup]
devices:
  - kind: palm_camera
    name: cam
    side: right
    role: thumb
    fps: 60
  - kind: tracking_camera
    name: tracking
"""

TOP_KEYS = (
    "rig, data_root, create_data_root, session, episodes_target_per_location, disk, triggers, recorder, "
    "simulation, devices, upload"
)
PALM_KEYS = "name, simulated, fps, latency_ms, kind, side, role, port, resolution, rotation, jpeg_quality, controls"
KINDS = "palm_camera, glove, tracking_camera, robot"


# -- shipped configs -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_config_loads(name: str) -> None:
    config = load_rig_config(CONFIGS / f"{name}.yaml")
    assert config.data_root.is_absolute()
    assert config.recorder.control_socket == config.data_root / "control.sock"
    simulated = {d.simulated for d in config.devices}
    assert simulated == ({False} if name.endswith("template") else {True})


def test_sim_single_contents() -> None:
    config = load_rig_config(CONFIGS / "sim-single.yaml")
    assert config.rig.id == "sim-single" and config.rig.embodiment == "human"
    assert config.data_root == (CONFIGS.parent / "data" / "sim-single")
    assert config.sides == ["right"]
    palms = {d.role: d for d in config.devices if isinstance(d, PalmCameraConfig)}
    assert palms["thumb"].rotation == 180 and palms["pinky"].rotation == 0
    assert all(p.resolution == (320, 240) and p.fps == 60.0 for p in palms.values())
    (glove,) = [d for d in config.devices if isinstance(d, GloveConfig)]
    assert glove.fps == 120.0
    (tracking,) = [d for d in config.devices if isinstance(d, TrackingCameraConfig)]
    assert tracking.resolution == (1280, 720) and tracking.fps == 60.0
    assert "Cafeteria" in config.session.locations and "spray_bottle" in config.session.tasks


def test_sim_bimanual_and_robot_contents() -> None:
    bimanual = load_rig_config(CONFIGS / "sim-bimanual.yaml")
    assert bimanual.sides == ["left", "right"]
    assert sum(isinstance(d, PalmCameraConfig) for d in bimanual.devices) == 4
    assert sum(isinstance(d, GloveConfig) for d in bimanual.devices) == 2
    robot = load_rig_config(CONFIGS / "sim-robot.yaml")
    assert robot.rig.embodiment == "robot"
    (arm,) = [d for d in robot.devices if isinstance(d, RobotConfig)]
    assert (arm.side, arm.hand, arm.fps) == ("right", "leap_v2", 30.0)
    assert not any(isinstance(d, (GloveConfig, TrackingCameraConfig)) for d in robot.devices)


def test_templates_carry_real_device_settings() -> None:
    config = load_rig_config(CONFIGS / "rig-single.template.yaml")
    (tracking,) = [d for d in config.devices if isinstance(d, TrackingCameraConfig)]
    assert tracking.intrinsics is not None and tracking.intrinsics.fx > 0
    assert all(d.port for d in config.devices if not isinstance(d, GloveConfig))
    (glove,) = [d for d in config.devices if isinstance(d, GloveConfig)]
    assert glove.driver == "manus" and glove.address.startswith("tcp://") and glove.serial
    bimanual = load_rig_config(CONFIGS / "rig-bimanual.template.yaml")
    assert {d.serial for d in bimanual.devices if isinstance(d, GloveConfig)} == {"REPLACE-ME-LEFT", "REPLACE-ME-RIGHT"}


# -- paths and defaults ----------------------------------------------------------------------------


def test_defaults_and_relative_data_root(tmp_path: Path) -> None:
    config = load_rig_config(write(tmp_path, BASE))
    assert isinstance(config, RigConfig)
    assert config.data_root == tmp_path / "data"  # relative to the config's folder, not the cwd
    assert config.recorder.control_socket == tmp_path / "data" / "control.sock"
    assert config.triggers.keys["page_down"] == "toggle" and config.triggers.debounce_ms == 300
    assert config.disk.min_free_gb_to_start == 2.0 and config.episodes_target_per_location == 100
    assert config.devices[0].fps == 60.0 and isinstance(config.devices[0].fps, float)


def test_home_override_and_socket(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    text = BASE.replace("data_root: data", "data_root: ~/dw") + "recorder:\n  control_socket: run/c.sock\n"
    path = write(tmp_path, text)
    config = load_rig_config(path)
    assert config.data_root == tmp_path / "home" / "dw"
    assert config.recorder.control_socket == tmp_path / "run" / "c.sock"
    overridden = load_rig_config(path, data_root_override=tmp_path / "elsewhere")
    assert overridden.data_root == tmp_path / "elsewhere"


# -- bad configs: exact one-line messages ----------------------------------------------------------

BAD = {
    "unknown top-level key": (BASE + "colour: red\n", f"16: colour: unknown key (known: {TOP_KEYS})"),
    "unknown key in a device": (
        BASE.replace("    fps: 60\n", "    fps: 60\n    colour: red\n"),
        f"14: devices[0].colour: unknown key (known: {PALM_KEYS})",
    ),
    "unknown nested key": (
        BASE.replace("  id: t1\n", "  id: t1\n  colour: x\n"),
        "3: rig.colour: unknown key (known: id, embodiment)",
    ),
    "missing required field": (BASE.replace("data_root: data\n", ""), "1: data_root: missing required field"),
    "missing device field": (BASE.replace("    name: cam\n", ""), "9: devices[0].name: missing required field"),
    "string for a number": (BASE.replace("fps: 60", "fps: fast"), "13: devices[0].fps: expected a number, got 'fast'"),
    "number for a string": (BASE.replace("name: cam", "name: 5"), "10: devices[0].name: expected a string, got 5"),
    "bool for an int": (
        BASE + "episodes_target_per_location: true\n",
        "16: episodes_target_per_location: expected an integer, got true",
    ),
    "float for an int": (
        BASE + "episodes_target_per_location: 1.5\n",
        "16: episodes_target_per_location: expected an integer, got 1.5",
    ),
    "bad literal": (
        BASE.replace("role: thumb", "role: index"),
        "12: devices[0].role: expected one of 'thumb', 'pinky', got 'index'",
    ),
    "bad int literal": (
        BASE.replace("fps: 60", "rotation: 45"),
        "13: devices[0].rotation: expected one of 0, 90, 180, 270, got 45",
    ),
    "unknown device kind": (
        BASE.replace("kind: palm_camera", "kind: lidar"),
        f"9: devices[0].kind: unknown kind 'lidar' (known: {KINDS})",
    ),
    "device without kind": (
        BASE.replace("  - kind: palm_camera\n    name: cam", "  - name: cam"),
        f"9: devices[0].kind: missing required field (one of: {KINDS})",
    ),
    "duplicate device name": (
        BASE.replace("name: tracking", "name: cam"),
        "15: devices[1].name: duplicate device name 'cam' (also devices[0])",
    ),
    "duplicate key": (
        BASE.replace("    fps: 60\n", "    fps: 60\n    fps: 30\n"),
        "14: devices[0].fps: duplicate key (first at line 13)",
    ),
    "wrong tuple length": (
        BASE.replace("fps: 60", "resolution: [1, 2, 3]"),
        "13: devices[0].resolution: expected a list of 2 items, got 3",
    ),
    "mapping expected": (BASE.replace("rig:\n  id: t1\n", "rig: t1\n"), "1: rig: expected a mapping, got 't1'"),
    "yaml syntax error": (
        BASE.replace("  tasks: [cup]", "  tasks: [cup"),
        "8: YAML syntax error: expected ',' or ']', but got ':' (while parsing a flow sequence started at line 7)",
    ),
    "empty file": ("", "1: empty file (expected a mapping of settings)"),
    "only comments": ("# nothing here\n", "1: empty file (expected a mapping of settings)"),
    "top level is a list": ("- a\n- b\n", "1: top level must be a mapping of settings, got a list"),
    "human rig without tracking camera": (
        BASE.replace("  - kind: tracking_camera\n    name: tracking\n", ""),
        "8: devices: a human rig needs a tracking_camera (it tracks the wrist)",
    ),
    "human rig with a robot": (
        BASE + "  - {kind: robot, name: arm, side: right}\n",
        "16: devices[2].kind: a human rig has no robot devices (embodiment: robot?)",
    ),
    "robot rig without robot": (
        BASE.replace("  id: t1", "  id: t1\n  embodiment: robot"),
        "9: devices: a robot rig needs at least one robot device",
    ),
    "two gloves on one side": (
        BASE + "  - {kind: glove, name: g1, side: left}\n  - {kind: glove, name: g2, side: left}\n",
        "17: devices[3].side: a second left glove (first: devices[2])",
    ),
    "two thumb cameras": (
        BASE + "  - {kind: palm_camera, name: cam2, side: right, role: thumb}\n",
        "16: devices[2].side: a second right thumb palm camera (first: devices[0])",
    ),
    "two tracking cameras": (
        BASE + "  - {kind: tracking_camera, name: t2}\n",
        "16: devices[2].kind: at most one tracking_camera per rig",
    ),
    "no devices": (BASE.split("devices:")[0] + "devices: []\n", "8: devices: needs at least one device"),
    "zero fps": (BASE.replace("fps: 60", "fps: 0"), "13: devices[0].fps: must be between 0.1 and 1000, got 0"),
    "zero resolution": (
        BASE.replace("fps: 60", "resolution: [0, 240]"),
        "13: devices[0].resolution: width must be between 1 and 8192, got 0",
    ),
    "negative latency": (
        BASE.replace("fps: 60", "latency_ms: -1"),
        "13: devices[0].latency_ms: must be between 0 and 5000, got -1",
    ),
    "chunk + fsync over 1 s": (
        BASE + "recorder:\n  chunk_seconds: 0.6\n  fsync_seconds: 0.5\n",
        "18: recorder.fsync_seconds: chunk_seconds + fsync_seconds must be <= 1.0 (at most 1 s of data "
        "may be lost on power loss), got 0.6 + 0.5",
    ),
    "bad rig id": (BASE.replace("id: t1", "id: t 1"), "2: rig.id: use only letters, digits, '_' and '-', got 't 1'"),
    "empty choice list": (BASE.replace("tasks: [cup]", "tasks: []"), "7: session.tasks: needs at least one entry"),
    "disk thresholds": (
        BASE + "disk:\n  min_free_gb_to_start: 1\n  min_free_gb_while_recording: 2\n",
        "18: disk.min_free_gb_while_recording: must be <= min_free_gb_to_start (1)",
    ),
    "bad trigger key": (
        BASE + "triggers:\n  keys:\n    pagedown: toggle\n",
        "18: triggers.keys.pagedown: not a single character nor a pynput key name (e.g. page_down)",
    ),
    "bad trigger action": (
        BASE + "triggers:\n  keys:\n    a: jump\n",
        "18: triggers.keys.a: expected one of 'toggle', 'start', 'stop', 'delete_last', 'quit', got 'jump'",
    ),
    "episodes target": (
        BASE + "episodes_target_per_location: 0\n",
        "16: episodes_target_per_location: must be between 1 and 1000000, got 0",
    ),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_config_message(tmp_path: Path, case: str) -> None:
    text, expected = BAD[case]
    path = write(tmp_path, text)
    assert error_of(path) == f"{path}:{expected}"


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.yaml"
    assert error_of(path) == f"{path}: no such file"


def test_error_fields() -> None:
    err = ConfigError("x.yaml", 12, "devices[2].fps", "expected a number, got 'fast'")
    assert str(err) == "x.yaml:12: devices[2].fps: expected a number, got 'fast'"
    assert (err.file, err.line, err.field) == ("x.yaml", 12, "devices[2].fps")


def test_merge_keys_and_anchors(tmp_path: Path) -> None:
    text = BASE.replace("  - kind: palm_camera\n", "  - &cam\n    kind: palm_camera\n").replace(
        "  - kind: tracking_camera\n", "  - <<: *cam\n    name: cam2\n    role: pinky\n  - kind: tracking_camera\n"
    )
    second = load_rig_config(write(tmp_path, text)).devices[1]
    assert isinstance(second, PalmCameraConfig)
    assert (second.name, second.role, second.side, second.fps) == ("cam2", "pinky", "right", 60.0)


# -- the generic loader on its own -----------------------------------------------------------------


@dataclass(kw_only=True)
class Inner:
    size: int = 1

    def validate(self) -> None:
        if self.size > 10:
            raise ConfigValueError("size", "must be <= 10")


@dataclass(kw_only=True)
class Outer:
    name: str
    ratio: float = 0.5
    path: Path | None = None
    sizes: tuple[int, ...] = ()
    counts: dict[str, int] = field(default_factory=dict)
    mode: Literal["a", "b"] = "a"
    either: int | str = 0
    inner: Inner = field(default_factory=Inner)
    inners: list[Inner] = field(default_factory=list)


def test_generic_loader_types(tmp_path: Path) -> None:
    text = (
        "name: n\nratio: 2\npath: /tmp/x\nsizes: [1, 2, 3]\ncounts: {a: 1}\nmode: b\neither: text\n"
        "inner: {size: 3}\ninners: [{size: 4}, {}]\n"
    )
    out = load_yaml_dataclass(Outer, write(tmp_path, text, "o.yaml"))
    assert out == Outer(
        name="n", ratio=2.0, path=Path("/tmp/x"), sizes=(1, 2, 3), counts={"a": 1}, mode="b",
        either="text", inner=Inner(size=3), inners=[Inner(size=4), Inner()],
    )
    assert load_yaml_dataclass(Outer, write(tmp_path, "name: n\npath: null\n", "o.yaml")).path is None


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("name: n\ninners:\n  - {size: 1}\n  - {size: 11}\n", "4: inners[1].size: must be <= 10"),
        ("name: n\nsizes: [1, x]\n", "2: sizes[1]: expected an integer, got 'x'"),
        ("name: n\ncounts: {a: 1.5}\n", "2: counts.a: expected an integer, got 1.5"),
        ("name: n\neither: [1]\n", "2: either: expected an integer or a string, got a list"),
        ("name: n\nmode: true\n", "2: mode: expected one of 'a', 'b', got true"),
        ("name: n\ninner: 3\n", "2: inner: expected a mapping, got 3"),
    ],
)
def test_generic_loader_errors(tmp_path: Path, text: str, expected: str) -> None:
    path = write(tmp_path, text, "o.yaml")
    with pytest.raises(ConfigError) as info:
        load_yaml_dataclass(Outer, path)
    assert str(info.value) == f"{path}:{expected}"


@pytest.mark.parametrize(("port", "problem"), [
    ("/dev/video0", "port /dev/video0 is a bare /dev/videoN, which changes between boots"),
    ('"3"', "port 3 is a camera number, which changes between boots"),
])
def test_a_real_cameras_port_must_be_a_stable_name(tmp_path: Path, port: str, problem: str) -> None:
    path = write(tmp_path, BASE.replace("    fps: 60\n", f"    fps: 60\n    port: {port}\n"))
    message = error_of(path)
    assert message.startswith(f"{path}:14: devices[0].port: {problem}") and "dexwild devices list" in message
    ok = BASE.replace("    fps: 60\n", "    fps: 60\n    port: /dev/v4l/by-id/usb-cam-video-index0\n")
    assert load_rig_config(write(tmp_path, ok)).devices[0].port == "/dev/v4l/by-id/usb-cam-video-index0"


def test_a_serial_glove_needs_its_port(tmp_path: Path) -> None:
    text = BASE + "  - kind: glove\n    name: glove\n    side: right\n    driver: serial\n"
    assert error_of(write(tmp_path, text)).endswith("devices[2].port: driver serial needs a port "
                                                    "(a /dev/serial/by-id/... path or a pyserial URL)")
    glove = load_rig_config(write(tmp_path, BASE + "  - kind: glove\n    name: glove\n    side: right\n")).devices[2]
    assert glove.driver == "manus" and glove.address == "tcp://localhost:8000"
