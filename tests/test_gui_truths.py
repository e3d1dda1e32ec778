"""Issue 11, item 5: small truths the collector reads. "Already running" names the other program
in collector words; `episodes list` before the first recording says there are none yet; a missing
Qt platform library is named in one line instead of Qt's abort. Real processes where it matters."""
from __future__ import annotations

import os
import sys
import subprocess

from app.config import load_rig_config
from app.gui import XCB_LIBRARIES, already_running_words, qt_platform_problem
from tests.conftest import REPO
from tests.helpers import SINGLE, dexwild, spawn, wait_for_line


def test_already_running_names_the_other_recorder_in_collector_words(tmp_path):
    data = tmp_path / "d"
    first = spawn("record", "--config", SINGLE, "--data-root", str(data), "--no-stdin")
    try:
        wait_for_line(first, "ready:")
        second = dexwild("record", "--config", SINGLE, "--data-root", str(data), "--no-stdin")
        assert second.returncode != 0
        [line] = [x for x in second.stderr.splitlines() if x.startswith("dexwild: error: ")]
        problem = line.removeprefix("dexwild: error: ")
        words = already_running_words(problem, load_rig_config(SINGLE, data))
        assert words.startswith("A DexWild recorder started by hand or by the computer's service is already recording"), words
        assert f"process {first.pid}" in words and "sim-single" in words
        assert ".sock" not in words and str(data) not in words  # no socket path, no folder
    finally:
        first.terminate()
        first.wait(20)


def test_episodes_list_before_the_first_recording_says_none_yet(tmp_path):
    r = dexwild("episodes", "list", "--data-root", str(tmp_path / "never"))
    assert r.returncode == 0 and r.stdout.startswith("No episodes yet: nothing has been recorded in"), r.stdout + r.stderr
    (tmp_path / "empty").mkdir()
    r = dexwild("episodes", "list", "--data-root", str(tmp_path / "empty"))
    assert r.returncode == 0 and r.stdout.startswith(f"No episodes yet in {tmp_path / 'empty'}."), r.stdout
    r = dexwild("episodes", "list", "--json", "--data-root", str(tmp_path / "empty"))
    assert r.returncode == 0 and r.stdout.strip() == "[]"  # scripts still read JSON


def test_a_missing_qt_library_is_named_with_its_package_in_one_line():
    def load(name: str) -> None:
        if name in ("libxcb-cursor.so.0", "libxkbcommon-x11.so.0"):
            raise OSError(f"{name}: cannot open shared object file")

    text = qt_platform_problem({"DISPLAY": ":0"}, load)
    assert text is not None and "\n" not in text
    assert "`sudo apt install libxcb-cursor0 libxkbcommon-x11-0`" in text
    assert qt_platform_problem({"DISPLAY": ":0"}, lambda name: None) is None
    assert qt_platform_problem({"QT_QPA_PLATFORM": "offscreen"}, load) is None
    assert "DISPLAY is not set" in qt_platform_problem({}, load)
    assert set(XCB_LIBRARIES.values()) >= {"libxcb-cursor0", "libxkbcommon-x11-0"}


def test_dexwild_gui_without_a_screen_says_so_in_one_line_and_starts_nothing(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM")}
    r = subprocess.run([sys.executable, "-m", "app", "gui", "--config", str(SINGLE), "--data-root", str(tmp_path / "d")],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("dexwild: error: no screen to show the window on") and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "d").exists()  # no recorder was started
