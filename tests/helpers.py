"""Helpers shared by several test modules: the `dexwild` command in real processes, config files
written and loaded, a virtual X screen. Test modules import from here, never from each other."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from app.config import load_rig_config
from tests.conftest import CONFIGS, REPO
from yamlconfig import ConfigError

SINGLE = str(CONFIGS / "sim-single.yaml")


def dexwild(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app", *args], cwd=REPO, capture_output=True, text=True, timeout=120, **kw)


def spawn(*args: str) -> subprocess.Popen:
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "app", *args], cwd=REPO, env=env, text=True,
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )


def wait_for_line(proc: subprocess.Popen, prefix: str, timeout: float = 30.0) -> str:
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if line.startswith(prefix):
            return line
    raise AssertionError(f"no line starting {prefix!r}; got: {''.join(seen)}")


def write(tmp_path: Path, text: str, name: str = "rig.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def error_of(path: Path, **kw: Path) -> str:
    """The one-line message of the ConfigError that loading `path` raises (kw: load_rig_config's)."""
    with pytest.raises(ConfigError) as info:
        load_rig_config(path, **kw)
    message = str(info.value)
    assert "\n" not in message and "Traceback" not in message
    return message


def one_line(exc_type: type[BaseException], fn) -> str:
    """fn() raises exc_type with a message of one line; that message."""
    with pytest.raises(exc_type) as info:
        fn()
    msg = str(info.value)
    assert msg and "\n" not in msg
    return msg


def start_xvfb(display: str, screen: str = "800x600x24") -> tuple[subprocess.Popen, str]:
    """Start Xvfb on `display` and wait for its socket."""
    proc = subprocess.Popen(["Xvfb", display, "-screen", "0", screen, "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while not os.path.exists(f"/tmp/.X11-unix/X{display[1:]}") and time.monotonic() < deadline:
        time.sleep(0.05)
    return proc, display


# ---- the recorder on a virtual clock ------------------------------------------------------------
from contextlib import contextmanager  # noqa: E402  (kept with the helper that needs it)
from typing import Iterator  # noqa: E402

from app.config import RigConfig  # noqa: E402
from devices.clock import VirtualClock  # noqa: E402
from recorder.recorder import Recorder  # noqa: E402


@contextmanager
def virtual_recorder(rig: RigConfig) -> Iterator[Recorder]:
    """The rig's recorder and devices on a fresh VirtualClock (`rec.clock`), opened with the calling
    thread attached and closed on leaving, still attached.

    Inside the block virtual time moves only while the calling thread waits on the clock
    (`rec.clock.sleep(s)`, `wait_until_ready(rec)`, recorder commands); anything else it does
    (reading files, time.sleep, a Qt wait) holds time still. It does not wait for the devices to
    deliver: call `wait_until_ready(rec)` for that. Every device of the rig must be simulated.
    """
    from app.wiring import build_recorder  # here: most users of this module need no devices

    if not all(cfg.simulated for cfg in rig.devices):
        raise ValueError("a virtual clock needs every device simulated (a real one cannot wait for it)")
    clock = VirtualClock()
    with clock.attached():  # before open(): otherwise time runs free while nobody holds it
        with build_recorder(rig, clock) as rec:
            yield rec


# ---- a ZED Mini factory calibration file (tests/test_zed_calibration.py, test_stereo_devices.py) ----
import math  # noqa: E402

import numpy as np  # noqa: E402

# A ZED Mini factory file as calib.stereolabs.com serves it (values of the kind such a file holds;
# the HD mode is the one a 2560x720 side-by-side frame uses), written out by zed_conf_text.
ZED_EYES = {  # mode: left fx fy cx cy, right fx fy cx cy
    "2K": ((1400.36, 1400.12, 1103.07, 622.413), (1399.04, 1398.86, 1112.62, 614.2)),
    "FHD": ((1400.36, 1400.12, 959.07, 541.413), (1399.04, 1398.86, 968.62, 533.2)),
    "HD": ((700.18, 700.06, 639.535, 361.7065), (699.52, 699.43, 644.31, 357.6)),
    "VGA": ((350.09, 350.03, 335.2675, 189.35325), (349.76, 349.715, 337.655, 187.3)),
}
ZED_D = ((-0.171204, 0.0254871, 0.000121315, -0.000326187, -0.000923122),
          (-0.169981, 0.0241532, -0.000241012, 0.000105963, -0.000471855))


def zed_conf_text() -> str:
    lines = []
    for mode, eyes in ZED_EYES.items():
        for eye, K, D in zip(("LEFT", "RIGHT"), eyes, ZED_D):
            lines += [f"[{eye}_CAM_{mode}]", *(f"{k}={v!r}" for k, v in zip(("fx", "fy", "cx", "cy"), K)),
                      *(f"{k}={v!r}" for k, v in zip(("k1", "k2", "p1", "p2", "k3"), D)), ""]
    lines += ["[STEREO]", "Baseline=62.9713"]
    for mode in ZED_EYES:
        lines += [f"TY_{mode}=0.0412", f"TZ_{mode}=-0.2172", f"CV_{mode}=0.00312", f"RX_{mode}=-0.00118", f"RZ_{mode}=0.00071"]
    return "\n".join(lines + ["", "[MISC]", "Sensor_ID=2", ""])


ZED_CONF = zed_conf_text()


def rodrigues(r: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, written out (not cv2's) to check the file's rotation against."""
    r = np.asarray(r, float)
    theta = float(np.linalg.norm(r))
    k = r / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * Kx + (1 - math.cos(theta)) * Kx @ Kx


def line_of(text: str, needle: str) -> int:
    """The 1-based line of `text` that is exactly `needle`."""
    return text.splitlines().index(needle) + 1
