"""The collector GUI: real widgets (offscreen Qt) on a real recorder with simulated devices, on a
virtual clock.

Virtual time moves only while the test's (attached) main thread sleeps on the clock, and Qt events
are processed only while it spins Qt, during which virtual time stands still. `_run_for` and
`_run_until` alternate the two: a step of virtual time, then Qt until the window has redrawn by its
own refresh timer. Commands the GUI issues run on its worker thread (not attached): a stop finishes
only once the main thread sleeps on the clock again, so results are waited for with these helpers.
"""
from __future__ import annotations

import json
import time
from contextlib import contextmanager
from typing import Callable, Iterator

import pytest
from PySide6.QtCore import Qt

from app.config import load_rig_config
from app.gui import gui_settings
from app.wiring import build_recorder
from devices.clock import VirtualClock
from tests.conftest import CONFIGS
from ui.card import short_id
from ui.main_window import MainWindow

STEP_S = 0.1  # virtual seconds between redraws (the stale threshold is 0.5 s)
REDRAW_TIMEOUT_MS = 5000  # the refresh timer ticks every 100 ms; this long without a redraw is a hung GUI thread


def _redraw(qtbot, window: MainWindow) -> None:
    """Spin Qt (virtual time frozen) until the window's refresh timer has redrawn it once more."""
    before = window.last_status  # a new snapshot object at every refresh
    qtbot.waitUntil(lambda: window.last_status is not before, timeout=REDRAW_TIMEOUT_MS)


def _run_for(qtbot, window: MainWindow, seconds: float, step: float = STEP_S) -> None:
    """Let exactly `seconds` of virtual time pass, redrawing the window after every step."""
    clock = window.client.recorder.clock
    end = clock.mono_ns() + round(seconds * 1e9)
    while clock.mono_ns() < end:
        clock.wait_until(min(clock.mono_ns() + round(step * 1e9), end))
        _redraw(qtbot, window)


def _run_until(qtbot, window: MainWindow, predicate: Callable[[], bool], timeout_s: float, what: str,
               step: float = STEP_S) -> float:
    """Step virtual time (redrawing after each step) until `predicate()`; returns the virtual
    seconds it took. Fails if it is not true within `timeout_s` virtual seconds."""
    clock = window.client.recorder.clock
    start = clock.mono_ns()
    end = start + round(timeout_s * 1e9)
    while not predicate():
        if clock.mono_ns() >= end:
            pytest.fail(f"not within {timeout_s:g} virtual s: {what}")
        clock.wait_until(min(clock.mono_ns() + round(step * 1e9), end))
        _redraw(qtbot, window)
    return (clock.mono_ns() - start) / 1e9


def _commands_done(qtbot, window: MainWindow, timeout_s: float = 5.0) -> None:
    """Wait until every command the GUI issued so far has finished and the window has taken in
    its result: the worker runs commands in order, so a no-op queued now finishes after them, and
    its done signal is delivered after theirs. (Like any command that succeeds, the no-op clears
    the window's command_error.)"""
    seen: list[str] = []
    label = f"test-probe-{time.monotonic_ns()}"

    def on_done(action: str, ok: bool, text: str) -> None:
        if action == label:
            seen.append(action)

    window.runner.done.connect(on_done)
    try:
        window.runner.call(label, lambda: None)
        _run_until(qtbot, window, lambda: bool(seen), timeout_s, "the GUI's commands to finish")
    finally:
        window.runner.done.disconnect(on_done)


@contextmanager
def _gui_on(config: str, tmp_path, qtbot) -> Iterator[MainWindow]:
    """The main window on a recorder of `config` on a virtual clock, every tile OK; the calling
    (main) thread is attached to the clock throughout. Not given to qtbot.addWidget: pytest-qt
    closes those before fixtures end, and closing waits for the GUI's command thread, which may
    still need virtual time (a stop) that only this thread can let pass."""
    rig = load_rig_config(CONFIGS / config, tmp_path / "data")
    clock = VirtualClock()
    rec = build_recorder(rig, clock)
    window = None
    try:
        with clock.attached():  # before open(): time must not run free while nobody holds it
            rec.open()
            window = MainWindow(rec, gui_settings(rig))
            window.show()
            _run_until(qtbot, window, lambda: all(t.state == "ok" for t in window.tiles.tiles.values()), 5.0,
                       "every device tile OK")
            yield window
            if window.isVisible():  # not closed by the test itself
                _commands_done(qtbot, window)  # nothing left waiting for time when closing waits for them
                window.close()
            window = None
    finally:
        if window is not None:  # failed: detached now, so time runs free and a command in flight ends
            window.close_now()
        rec.close()


@pytest.fixture
def gui(qtbot, tmp_path):
    with _gui_on("sim-single.yaml", tmp_path, qtbot) as window:
        yield window


def _recording(window) -> bool:
    return window.client.recorder.status().state == "recording"


def test_start_stop_by_button_and_by_clicker_key(qtbot, gui):
    qtbot.mouseClick(gui.start_stop, Qt.LeftButton)
    _run_until(qtbot, gui, lambda: gui.indicator.recording is True, 2.0, "the indicator shows recording")
    assert gui.start_stop.text() == "STOP" and "REC" in gui.indicator.text()
    _run_for(qtbot, gui, 0.6)
    qtbot.mouseClick(gui.start_stop, Qt.LeftButton)
    _commands_done(qtbot, gui)
    assert gui.indicator.recording is False and gui.start_stop.text() == "START"
    last = gui.client.recorder.status().last_episode
    assert last is not None and f"Last: {short_id(last.episode_id)}" in gui.last_label.text()
    # 0.6 s is under the server's minimum: recorded and kept on disk, not counted toward the target.
    assert gui.counter.text() == "0 / 100 at Cafeteria (+1 to delete)"
    assert f"Will be rejected: too short ({last.duration_s:.1f} s). Press Page Up twice to delete." in gui.last_label.text()
    # The clicker: Page Down toggles (a bounce within the debounce time is ignored).
    qtbot.keyClick(gui, Qt.Key_PageDown)
    qtbot.keyClick(gui, Qt.Key_PageDown)  # the bounce: were it a second toggle, the episode would stop at once
    _run_until(qtbot, gui, lambda: _recording(gui), 2.0, "a recording started by Page Down")
    _run_for(qtbot, gui, 0.4)  # past the debounce, which runs on the recorder's clock
    _commands_done(qtbot, gui)
    assert _recording(gui)
    qtbot.keyClick(gui, Qt.Key_PageDown)
    _commands_done(qtbot, gui)
    assert not _recording(gui) and gui.indicator.recording is False
    assert gui.client.recorder.status().count_at_location == 2


def _record_one(qtbot, gui) -> str:
    gui.runner.run("start")
    _run_until(qtbot, gui, lambda: _recording(gui), 2.0, "recording")
    _run_for(qtbot, gui, 0.3)
    gui.runner.run("stop")
    _commands_done(qtbot, gui)
    episode_id = gui.client.recorder.status().deletable
    assert episode_id is not None
    return episode_id


def test_delete_last_asks_first_and_undo_restores(qtbot, gui):
    episode_id = _record_one(qtbot, gui)
    assert gui.delete_button.isEnabled()  # redrawn when the stop finished
    qtbot.mouseClick(gui.delete_button, Qt.LeftButton)
    box = gui.confirm_box
    assert box is not None and short_id(episode_id) in box.text()
    qtbot.mouseClick(box.no_button, Qt.LeftButton)
    _commands_done(qtbot, gui)  # a delete issued by Cancel would have finished before this
    assert gui.client.recorder.status().count_at_location == 1 and not gui.deleted and gui.confirm_box is None
    qtbot.mouseClick(gui.delete_button, Qt.LeftButton)
    qtbot.mouseClick(gui.confirm_box.yes_button, Qt.LeftButton)
    _commands_done(qtbot, gui)
    assert gui.deleted == [episode_id]
    assert gui.client.recorder.status().count_at_location == 0
    assert (gui.client.recorder.store.root / "trash" / gui.client.recorder.session / f"{episode_id}.mcap").exists()
    assert gui.undo_button.isEnabled()
    qtbot.mouseClick(gui.undo_button, Qt.LeftButton)
    _commands_done(qtbot, gui)
    assert not gui.deleted
    assert gui.client.recorder.status().count_at_location == 1


def test_unplugged_device_turns_its_tile_red_and_back(qtbot, gui):
    glove = next(d for d in gui.client.recorder.devices if d.name == "right_glove")
    tile = gui.tiles.tiles["right_glove"]
    glove.unplug()
    _run_until(qtbot, gui, lambda: tile.state == "disconnected", 1.0, "the glove's tile red within 1 s of unplug")
    assert tile.state_label.text() == "DISCONNECTED" and "c62828" in tile.styleSheet()
    assert any("Right glove is disconnected" in t for t in gui.banners.texts)
    _run_for(qtbot, gui, 1.0)  # past a reconnect attempt (1 s after the failure): still unplugged, still red
    assert tile.state == "disconnected"
    glove.replug()
    _run_until(qtbot, gui, lambda: tile.state == "ok", 3.0, "the glove's tile OK after replug")
    assert tile.state_label.text() == "OK"
    assert not any("glove" in t for t in gui.banners.texts)


def test_tracking_indicator_follows_occlusion_and_warns_under_75_percent(qtbot, gui):
    cam = next(d for d in gui.client.recorder.devices if d.name == "tracking")
    cam.occlude("right", False)
    _run_until(qtbot, gui, lambda: gui.tracking.seen["right"] is True, 2.0, "the right cube tracked")
    assert gui.tracking.labels["right"].text() == "Right cube: TRACKED"
    gui.runner.run("start")
    _run_until(qtbot, gui, lambda: _recording(gui), 2.0, "recording")
    cam.occlude("right", True)
    _run_until(qtbot, gui, lambda: gui.tracking.seen["right"] is False, 2.0, "the right cube not seen")
    assert gui.tracking.labels["right"].text() == "Right cube: NOT SEEN"
    _run_until(qtbot, gui, lambda: "Cube tracked under 75%" in gui.tracking.warning.text(), 3.0,
               "the under-75% warning")
    cam.occlude("right", None)
    gui.runner.run("stop")
    _commands_done(qtbot, gui)
    assert not _recording(gui)


def test_disk_low_banner_and_refused_start(qtbot, gui):
    gui.client.recorder.settings.min_free_gb_to_start = gui.client.recorder.store.free_gb() + 1000
    qtbot.mouseClick(gui.start_stop, Qt.LeftButton)
    _run_until(qtbot, gui, lambda: gui.command_error.startswith("disk low"), 1.0, "the start refused, with the reason")
    assert any("disk is almost full" in t for t in gui.banners.texts)
    assert not _recording(gui) and gui.indicator.recording is False


def test_previews_tracking_view_upload_panel_and_session_memory(qtbot, gui, tmp_path):
    # Frames are there (every tile is OK): the previews need only the preview thread and Qt, no more time.
    qtbot.waitUntil(lambda: all(v.shown > 0 for v in gui.palm_views.values()), timeout=5000)
    gui.show_tracking_view()
    qtbot.waitUntil(lambda: gui.tracking_view.view.shown > 0, timeout=5000)
    gui.tracking_view.close()
    assert gui.upload_label.text() == "Upload: not configured (see docs/UPLOAD.md)"
    gui.location.setCurrentText("Lab")
    _commands_done(qtbot, gui)
    assert gui.client.recorder.status().location == "Lab"
    assert gui.counter.text() == "0 / 100 at Lab"
    assert json.loads(gui.settings.session_file.read_text())["location"] == "Lab"
    # Touch-sized controls on an 800x480 screen.
    assert gui.start_stop.height() >= 64 and gui.delete_button.height() >= 64
    assert gui.minimumSizeHint().width() <= 800 and gui.minimumSizeHint().height() <= 480


def test_the_gui_stays_responsive_while_a_device_hangs(qtbot, gui):
    """A device whose read() blocks forever: its tile goes stale, the window keeps redrawing."""
    clock = gui.client.recorder.clock
    palm = next(d for d in gui.client.recorder.devices if d.name == "right_palm_pinky")
    release = clock.event()  # a wait on the clock that never ends (until released): time goes on
    original = palm.sample
    palm.sample = lambda t: (clock.wait(release, None), original(t))[1]  # the simulated camera hangs
    tile = gui.tiles.tiles["right_palm_pinky"]
    try:
        # Stale after max(0.5 s, 5 frame periods) without data (devices/runner.py): not yet at 0.4 s...
        _run_for(qtbot, gui, 0.4)
        assert tile.state == "ok"
        # ...red by 1 s after the hang.
        _run_for(qtbot, gui, 0.6)
        assert tile.state == "stale" and "c62828" in tile.styleSheet() and tile.state_label.text() == "NO DATA"
        assert any("Right palm pinky is not sending data" in t for t in gui.banners.texts)
        # Still redrawing by its own timer (the GUI thread never waits for a device): a few more
        # ticks, however slowly the machine runs them.
        ticks = []
        gui.timer.timeout.connect(lambda: ticks.append(1))
        qtbot.waitUntil(lambda: len(ticks) >= 3, timeout=REDRAW_TIMEOUT_MS)
        assert tile.state == "stale"
    finally:
        release.set()
        palm.sample = original
    _run_until(qtbot, gui, lambda: tile.state == "ok", 2.0, "the camera's tile OK once it delivers again")


def test_config_problem_is_a_plain_banner_not_a_traceback(qtbot, tmp_path):
    from app.gui import config_problem_text
    from yamlconfig import ConfigError
    from ui.error_window import ProblemWindow

    bad = tmp_path / "rig.yaml"
    bad.write_text((CONFIGS / "sim-single.yaml").read_text().replace("fps: 120", "fps: fast"))
    with pytest.raises(ConfigError) as err:
        load_rig_config(bad)
    window = ProblemWindow("Configuration problem", config_problem_text(err.value))
    qtbot.addWidget(window)
    window.show()
    [text] = window.banners.texts
    assert "expected a number" in text and "devices[2].fps" in text and str(bad) in text
    assert "Traceback" not in text


@pytest.mark.parametrize("config", ["sim-single.yaml", "sim-bimanual.yaml", "sim-robot.yaml"])
def test_layout_fits_an_800x480_touchscreen(qtbot, tmp_path, config):
    with _gui_on(config, tmp_path, qtbot) as window:
        _redraw(qtbot, window)  # the OK tiles' new styles polished and laid out
        hint = window.minimumSizeHint()
        assert hint.width() <= 800 and hint.height() <= 480, hint
        assert window.start_stop.height() >= 64 and window.delete_button.height() >= 64
