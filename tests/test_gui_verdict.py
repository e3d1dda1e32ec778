"""Issue 11, items 1 and 2: the verdict after STOP (the server's thresholds, shared through
contract/quality.py) and deleting with the pedal alone, on the real window and a real recorder with
simulated devices on a virtual clock (the helpers of tests/test_gui.py)."""
from __future__ import annotations

import pytest
from PySide6.QtCore import Qt

from app.config import load_rig_config
from app.wiring import build_recorder
from contract import quality
from contract.manifest import read_manifest
from devices.clock import VirtualClock
from recorder.messages import RecorderStatus
from tests.conftest import CONFIGS
from tests.test_gui import _commands_done, _recording, _run_for, _run_until
from tests.test_control import window_served  # noqa: F401  (a fixture: a recorder serving a window)
from trainer.process.config import FilterConfig
from ui.card import short_id


@pytest.fixture
def gui(qtbot, tmp_path):
    from tests.test_gui import _gui_on

    with _gui_on("sim-single.yaml", tmp_path, qtbot) as window:
        yield window


def _pedal(qtbot, gui, key) -> None:
    """One press of the clicker/pedal key in the window, past the recorder's debounce."""
    qtbot.keyClick(gui.confirm_box if gui.confirm_box is not None else gui, key)
    _commands_done(qtbot, gui)
    _run_for(qtbot, gui, 0.35)


def _record(qtbot, gui, seen_s: float, hidden_s: float = 0.0) -> str:
    """One episode by the pedal: the right cube seen for `seen_s`, then hidden for `hidden_s`."""
    cam = next(d for d in gui.client.recorder.devices if d.name == "tracking")
    cam.occlude("right", False)
    _pedal(qtbot, gui, Qt.Key_PageDown)
    assert _recording(gui)
    _run_for(qtbot, gui, max(seen_s - 0.35, 0.0))
    if hidden_s:
        cam.occlude("right", True)
        _run_for(qtbot, gui, hidden_s)
    _pedal(qtbot, gui, Qt.Key_PageDown)
    cam.occlude("right", None)
    assert not _recording(gui)
    return gui.client.recorder.status().last_episode.episode_id


def test_the_verdict_stays_after_stop_and_only_passing_episodes_count(qtbot, gui):
    good = _record(qtbot, gui, 2.4)
    assert gui.counter.text() == "1 / 100 at Cafeteria"
    assert "Will be kept" in gui.last_label.text() and "recorder's estimate" in gui.last_label.text()
    bad = _record(qtbot, gui, 1.2, 1.4)  # hidden over half of it
    st = gui.client.recorder.status()
    share = st.last_episode.verdict.tracked_share["right"]
    assert share < 0.75 and st.last_episode.verdict.status == quality.REJECT
    text = gui.last_label.text()
    assert f"Will be rejected: {share:.0%} tracked. Press Page Up twice to delete." in text, text
    assert "c62828" in gui.last_label.styleSheet()  # red
    assert gui.tracking.warning.text() == ""  # the live warning is for recording; the card stays
    assert gui.counter.text() == "1 / 100 at Cafeteria (+1 to delete)"
    # The verdict is kept in the manifest, so the count after a restart judges it the same way.
    m = read_manifest(gui.client.recorder.store.root / gui.client.recorder.session / f"{bad}.json")
    assert quality.manifest_verdict(m.duration_s, m.extra).status == quality.REJECT
    assert good != bad


def test_a_pedal_bounce_does_not_add_to_the_counter(qtbot, gui):
    qtbot.keyClick(gui, Qt.Key_PageDown)
    _commands_done(qtbot, gui)
    _run_for(qtbot, gui, 0.31)  # just past the 0.3 s debounce: a real second press
    qtbot.keyClick(gui, Qt.Key_PageDown)
    _commands_done(qtbot, gui)
    assert not _recording(gui)
    st = gui.client.recorder.status()
    assert st.count_at_location == 1 and st.passed_at_location == 0
    assert gui.counter.text().startswith("0 / 100")
    assert "Will be rejected: too short" in gui.last_label.text()


def test_delete_with_the_pedal_alone_walks_back_and_undo_restores(qtbot, gui):
    first = _record(qtbot, gui, 2.2)
    second = _record(qtbot, gui, 2.2)
    # Page Up asks; Page Down answers No (and starts nothing); Enter does nothing.
    _pedal(qtbot, gui, Qt.Key_PageUp)
    box = gui.confirm_box
    assert box is not None and short_id(second) in box.text()
    # The buttons name the pedal's keys, not Space or Enter (which the question ignores).
    assert "(Page Down)" in box.no_button.text() and "Page Up" in box.yes_button.text(), \
        (box.no_button.text(), box.yes_button.text())
    qtbot.keyClick(box, Qt.Key_Return)
    _commands_done(qtbot, gui)
    assert gui.confirm_box is box and box.isVisible()  # Enter never silently cancels
    _pedal(qtbot, gui, Qt.Key_PageDown)
    assert gui.confirm_box is None and not _recording(gui) and not gui.deleted
    assert f"Not deleted: {short_id(second)} is kept." in gui.banners.texts
    assert gui.client.recorder.status().count_at_location == 2
    # Page Up twice: Yes.
    _pedal(qtbot, gui, Qt.Key_PageUp)
    _pedal(qtbot, gui, Qt.Key_PageUp)
    _commands_done(qtbot, gui)
    assert gui.deleted == [second]
    text = gui.last_label.text()
    assert f"Deleted {short_id(second)}" in text and f"Last: {short_id(first)}" in text
    assert gui.counter.text() == "1 / 100 at Cafeteria"
    # Again: the one before it.
    _pedal(qtbot, gui, Qt.Key_PageUp)
    assert short_id(first) in gui.confirm_box.text()
    _pedal(qtbot, gui, Qt.Key_PageUp)
    _commands_done(qtbot, gui)
    assert gui.deleted == [second, first] and gui.counter.text() == "0 / 100 at Cafeteria"
    assert "No earlier episode here" in gui.last_label.text()
    qtbot.mouseClick(gui.undo_button, Qt.LeftButton)
    _commands_done(qtbot, gui)
    assert gui.deleted == [second] and gui.counter.text() == "1 / 100 at Cafeteria"
    assert f"Last: {short_id(first)}" in gui.last_label.text()


def test_delete_while_recording_says_stop_first_and_goes_away(qtbot, gui):
    _pedal(qtbot, gui, Qt.Key_PageDown)
    assert _recording(gui)
    _pedal(qtbot, gui, Qt.Key_PageUp)
    assert gui.confirm_box is None and "Stop first, then delete." in gui.banners.texts
    _pedal(qtbot, gui, Qt.Key_PageDown)  # the pedal stops as always: the window asks nothing
    assert not _recording(gui)
    qtbot.waitUntil(lambda: "Stop first, then delete." not in gui.banners.texts, timeout=10000)


def test_delete_walks_back_into_the_session_before_a_restart(qtbot, tmp_path):
    from tests.test_gui import _gui_on

    with _gui_on("sim-single.yaml", tmp_path, qtbot) as window:
        before = _record(qtbot, window, 2.2)
    with _gui_on("sim-single.yaml", tmp_path, qtbot) as window:
        st = window.client.recorder.status()
        assert st.deletable == before and st.last_episode.episode_id == before
        assert f"Last: {short_id(before)}" in window.last_label.text() and window.counter.text() == "1 / 100 at Cafeteria"
        _pedal(qtbot, window, Qt.Key_PageUp)
        assert short_id(before) in window.confirm_box.text()
        qtbot.mouseClick(window.confirm_box.yes_button, Qt.LeftButton)  # "Yes, delete" by touch
        _commands_done(qtbot, window)
        assert window.deleted == [before] and window.client.recorder.status().count_at_location == 0


def test_the_server_filter_and_the_window_share_one_definition():
    th = FilterConfig().thresholds()
    assert th == quality.QualityThresholds()
    v = quality.judge(10.0, {"right": 0.69}, {"right": 0.05}, th)
    assert v.status == quality.REJECT
    assert v.reasons == ("wrist tracked in only 69% of the episode (right; needs 75%)",)
    assert quality.judge(0.3, {"right": 1.0}, {}, th).reasons == ("too short: 0.3 s < 2.0 s",)
    assert quality.judge(3.0, {"left": 0.9, "right": None}, {"left": 0.3}, th).reasons == (
        "glove dropouts: 0.30 s without glove data (left)",)
    assert quality.judge(3.0, {"right": 0.75}, {"right": 0.25}, th).passes
    # A verdict survives the status' JSON round trip (the window in another process).
    with pytest.raises(ValueError, match="not an episode verdict"):
        quality.Verdict.from_dict({"status": "maybe"})


def test_status_round_trip_carries_the_verdict(tmp_path):
    import json

    rig = load_rig_config(CONFIGS / "sim-single.yaml", tmp_path / "data")
    clock = VirtualClock()
    rec = build_recorder(rig, clock)
    with clock.attached():
        rec.open()
        try:
            rec.start()
            clock.sleep(0.5)
            rec.stop()
            st = rec.status()
            back = RecorderStatus.from_dict(json.loads(json.dumps(st.to_dict())))
            assert back.last_episode.verdict == st.last_episode.verdict
            assert back.last_episode.verdict.reasons[0].startswith("too short")
        finally:
            rec.close()


def test_the_pedal_in_the_recorder_process_answers_the_windows_question_over_the_socket(qtbot, window_served):  # noqa: F811
    """The field's arrangement: the pedal is read by the recorder process, the window is a socket
    client. Page Up asks, Page Down answers No (and starts nothing), Page Up twice deletes."""
    import time

    from app.config import load_rig_config as load
    from app.gui import gui_settings
    from recorder.control import send_command
    from recorder.remote import RemoteClient
    from ui.main_window import MainWindow

    rec, path, dispatch = window_served
    send_command(path, "start")
    time.sleep(0.3)
    episode = send_command(path, "stop")["result"]
    client = RemoteClient(path)
    client.connect()
    window = MainWindow(client, gui_settings(load(CONFIGS / "sim-single.yaml")), session_from_recorder=True)
    qtbot.addWidget(window)
    window.show()
    qtbot.waitUntil(lambda: "Will be rejected: too short" in window.last_label.text(), timeout=5000)

    def pedal(key: str) -> None:
        send_command(path, "key", key=key)
        time.sleep(0.35)  # past the recorder's debounce

    pedal("page_up")
    qtbot.waitUntil(lambda: window.confirm_box is not None and dispatch.asking, timeout=5000)
    pedal("page_down")
    qtbot.waitUntil(lambda: window.confirm_box is None, timeout=5000)
    qtbot.waitUntil(lambda: not dispatch.asking, timeout=5000)  # the window said so on its next poll
    assert rec.status().state == "idle" and rec.status().deletable == episode
    pedal("page_up")
    qtbot.waitUntil(lambda: window.confirm_box is not None, timeout=5000)
    pedal("page_up")
    qtbot.waitUntil(lambda: window.deleted == [episode], timeout=5000)
    assert rec.status().deletable is None and f"Deleted {short_id(episode)}" in window.last_label.text()
    qtbot.waitUntil(lambda: not dispatch.asking, timeout=5000)
    pedal("page_down")  # no question open any more: the pedal records again, in the recorder at once
    assert rec.status().state == "recording"
    send_command(path, "stop")
    window.close()


def test_a_collector_not_listed_types_their_name_on_screen(qtbot, gui):
    from ui.session_combo import ADD_ROW

    combo = gui.collector
    before = combo.currentText()
    assert combo.itemText(combo.count() - 1) == ADD_ROW
    combo.setCurrentIndex(combo.count() - 1)  # the "Add a name…" row
    assert combo.dialog is not None
    combo.dialog.reject()  # cancelled: back to who it was, nothing sent
    assert combo.currentText() == before and combo.dialog is None
    combo.setCurrentIndex(combo.count() - 1)
    combo.dialog.textValueSelected.emit("   ")  # empty: asked again, saying why
    assert combo.dialog is not None and "cannot be empty" in combo.dialog.labelText()
    assert combo.currentText() == before
    combo.dialog.textValueSelected.emit("zoe\x07")
    assert "control characters" in combo.dialog.labelText()
    combo.dialog.textValueSelected.emit(" Zoe Park ")
    _commands_done(qtbot, gui)
    assert combo.dialog is None and combo.currentText() == "Zoe Park"
    assert gui.client.recorder.status().collector == "Zoe Park"
    assert "Zoe Park" in combo.entries() and combo.entries().count("Zoe Park") == 1
    # Typed again in other letters: the listed one is picked, not a duplicate.
    combo.setCurrentIndex(combo.count() - 1)
    combo.dialog.textValueSelected.emit("zoe park")
    assert combo.entries().count("Zoe Park") == 1 and combo.currentText() == "Zoe Park"


def test_closing_the_window_while_recording_asks(qtbot, tmp_path):
    from tests.test_gui import _gui_on
    from ui.questions import DISCARD, KEEP_RECORDING, STOP_AND_SAVE

    with _gui_on("sim-single.yaml", tmp_path / "a", qtbot) as window:
        _pedal(qtbot, window, Qt.Key_PageDown)
        window.close()
        box = window.close_box
        assert box is not None and window.isVisible() and _recording(window)
        assert [b.text() for b in box.buttons_by_code.values()] == ["Stop and save", "Keep recording", "Discard (to the trash)"]
        assert all(b.minimumHeight() >= 48 for b in box.buttons_by_code.values())
        qtbot.mouseClick(box.buttons_by_code[KEEP_RECORDING], Qt.LeftButton)
        _commands_done(qtbot, window)
        assert window.isVisible() and _recording(window) and window.close_box is None
        window.close()
        qtbot.mouseClick(window.close_box.buttons_by_code[STOP_AND_SAVE], Qt.LeftButton)
        _commands_done(qtbot, window)
        assert not window.isVisible() and not _recording(window)
        st = window.client.recorder.status()
        assert st.count_at_location == 1 and st.last_episode is not None
    with _gui_on("sim-single.yaml", tmp_path / "b", qtbot) as window:
        _pedal(qtbot, window, Qt.Key_PageDown)
        episode = window.client.recorder.status().episode_id
        window.close()
        qtbot.mouseClick(window.close_box.buttons_by_code[DISCARD], Qt.LeftButton)
        _commands_done(qtbot, window)
        rec = window.client.recorder
        assert not window.isVisible() and not _recording(window) and rec.status().count_at_location == 0
        assert (rec.store.root / "trash" / rec.session / f"{episode}.mcap").exists()


def test_the_pedal_starts_recording_with_a_dropdown_open(qtbot, gui):
    gui.task.showPopup()
    view = gui.task.view()
    qtbot.waitUntil(view.isVisible, timeout=5000)
    assert view.sizeHintForRow(0) >= 48, "dropdown rows are touch targets"
    before = gui.task.currentText()
    qtbot.keyClick(view, Qt.Key_PageDown)
    _commands_done(qtbot, gui)
    assert _recording(gui) and gui.task.currentText() == before and not view.isVisible()
    _run_for(qtbot, gui, 0.35)
    _pedal(qtbot, gui, Qt.Key_PageDown)
    assert not _recording(gui)


def test_the_tracking_view_keeps_the_rec_bar_and_names_each_cube(qtbot, gui):
    import numpy as np

    from contract import topics
    from ui.previews import cube_hint

    cam = next(d for d in gui.client.recorder.devices if d.name == "tracking")
    cam.occlude("right", False)
    gui.show_tracking_view()
    view = gui.tracking_view
    _run_until(qtbot, gui, lambda: view.cube_labels["right"].text() == "Right cube: TRACKED", 3.0, "the right cube TRACKED")
    seen, at = gui.previews.cubes["right"]
    img = gui.previews.images[topics.TRACKING_IMAGE]
    h, w = img.shape[:2]
    green = np.all(np.abs(img.astype(int) - [0, 230, 118]) < 10, axis=2)
    ys, xs = np.nonzero(green)
    assert seen and len(xs) > 20
    # The outline is drawn around where the cube was found on this very frame.
    assert abs(xs.mean() / w - at[0]) < 0.1 and abs(ys.mean() / h - at[1]) < 0.1
    qtbot.keyClick(view, Qt.Key_PageDown)  # the open view has the focus: the pedal still works
    _commands_done(qtbot, gui)
    _run_until(qtbot, gui, lambda: view.indicator.recording is True, 2.0, "the REC bar in the tracking view")
    assert "REC" in view.indicator.text()
    cam.occlude("right", True)
    _run_until(qtbot, gui, lambda: "NOT SEEN" in view.cube_labels["right"].text(), 3.0, "the right cube NOT SEEN")
    assert view.cube_labels["right"].text() == "Right cube: NOT SEEN: turn the wrist so the cube faces the camera"
    cam.occlude("right", None)
    _pedal(qtbot, gui, Qt.Key_PageDown)
    view.close()
    assert cube_hint(False, (0.97, 0.5)) == "step back into view" and cube_hint(True, None) == ""
    assert view.width() <= 800 and view.sizeHint().height() <= 480


def test_long_episode_ids_are_shortened_for_display():
    from datetime import datetime, timezone

    local = datetime(2026, 12, 15, 6, 47, 38, tzinfo=timezone.utc).astimezone()
    assert short_id("sim-single-20261215T064738Z-003") == f"{local:%H:%M} #003"
    assert short_id("a-robot-episode") == "a-robot-episode"  # another program's ids: whole
