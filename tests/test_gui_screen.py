"""The real `dexwild gui` process on Xvfb (Qt's xcb platform), with the recorder process it starts,
driven through the recorder's control socket and photographed with ImageMagick's `import` while
recording. Set DEXWILD_UPDATE_DOCS=1 to keep the picture as docs/gui.png."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import cv2
import numpy as np

from recorder.control import ControlError, send_command
from tests.conftest import CONFIGS, REPO
from tests.helpers import start_xvfb


def _red_share(img: np.ndarray) -> float:
    """The share of the screen in the recording bar's red (#d50000)."""
    return float(np.all(np.abs(img.astype(int) - [0, 0, 213]) < 30, axis=2).mean())


def test_screenshot_of_the_main_window_while_recording(tmp_path):
    for tool in ("Xvfb", "import"):
        assert shutil.which(tool), f"{tool} is required (installed by .ci/run)"
    xvfb, display = start_xvfb(":89", "800x480x24")
    data = tmp_path / "d"
    env = os.environ | {"DISPLAY": display, "QT_QPA_PLATFORM": "xcb", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "app", "gui", "--config", str(CONFIGS / "sim-single.yaml"),
                             "--data-root", str(data)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sock = data / "control.sock"
    try:
        deadline = time.monotonic() + 30
        status = None
        while time.monotonic() < deadline:
            try:
                status = send_command(sock, "status")["status"]
                if all(d["state"] == "ok" for d in status["devices"]):
                    break
            except ControlError:
                pass
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(0.2)
        assert status is not None, "the GUI never answered on its control socket"
        assert send_command(sock, "start")["ok"]
        # Photograph once the episode has run a little and the window shows the red recording bar.
        deadline = time.monotonic() + 20
        while send_command(sock, "status")["status"]["elapsed_s"] < 0.5:
            assert time.monotonic() < deadline, "the episode never reached 0.5 s"
            time.sleep(0.05)
        shot = tmp_path / "gui.png"
        while True:
            subprocess.run(["import", "-window", "root", str(shot)], check=True, env=env, timeout=30)
            img = cv2.imread(str(shot))
            assert img is not None, "import wrote no readable picture"
            red = _red_share(img)
            if red > 0.01:
                break
            assert time.monotonic() < deadline, f"recording indicator not visible within 20 s ({red:.3%} red pixels)"
            time.sleep(0.1)
        assert send_command(sock, "stop")["ok"]
        assert send_command(sock, "quit")["ok"]  # the recorder quits, and the window it started with it
        assert proc.wait(20) == 0
    finally:
        proc.kill()
        try:  # the recorder outlives its window: a test that failed while recording must end it too
            send_command(sock, "quit", 5.0, retry_s=1.0)
        except ControlError:
            pass
        xvfb.terminate()
        xvfb.wait(5)
    assert img.shape[:2] == (480, 800)
    assert img.std() > 20  # a drawn window, not an empty screen
    assert len(list(data.glob("*/*.mcap"))) == 1
    assert (data / "recorder.log").read_text().count("started by dexwild gui") == 1
    assert not sock.exists(), "the recorder it started ended"
    if os.environ.get("DEXWILD_UPDATE_DOCS") == "1":
        shutil.copy(shot, REPO / "docs" / "gui.png")
