"""Issue 11: a whole collecting loop with the pedal alone, on the real `dexwild gui` process (which
starts its recorder process) on Xvfb with Qt's xcb platform. Keys are sent by xdotool (XTEST), as a
USB clicker or foot pedal sends them: Page Down starts and stops, Page Up deletes (the rig's trigger
map). The recorder's state is read from its control socket (`status`, `tracking`), never driven
through it; the window is read from the screen (`import -window root`), its questions by their X
window titles. What no key does is done as a collector does it, with a click where the button is
drawn (found by its fill colour, ui/style.py; the collector list at its place, top left). The window
is closed as a window manager's close button does it (WM_DELETE_WINDOW; bare Xvfb has no manager).

The harness (the process on Xvfb, the keys, reading the screen) is tests/xvfb_gui.py.

The screenshots of each state are docs/collector/*.png (docs/COLLECTOR.md): written there only
with DEXWILD_UPDATE_DOCS=1; without it the test still checks that each one shows a drawn window.

The cube leaves the simulated tracking camera's view at scene times the test computes from the
rig's simulation settings (devices/sim/world.py: a pure function of seed and time), so one episode
is recorded while the cube is out of view: that one the verdict rejects.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import cv2
import pytest

from contract import quality
from recorder.control import send_command
from tests import xvfb_gui as w
from tests.conftest import REPO
from tests.xvfb_gui import (CLOSE_TITLE, COLLECTOR_LIST, DEBOUNCE_S, DELETE_TITLE, DOC_IMAGE_BYTES, DOCS, RED_TEXT_PX,
                            SCREEN, SHOTS, TITLE, VIEW_TITLE, WAIT_S)
from ui import style

pytestmark = pytest.mark.realtime  # its recorder records in real time: run alone (pyproject.toml)


def test_the_pedal_alone_records_judges_deletes_and_undoes(start_gui):
    """Record 3 (one with the cube out of view: red verdict after STOP), delete that one with Page
    Up twice, undo; a bounce; the pedal with a list open; the tracking view; close while recording."""
    rig = start_gui()
    window = w.ready(rig)
    out_at = w.first_out_of_view(rig.folder / "rig.yaml")
    ready = rig.shot("ready", lambda img: w.idle(img) and w.filled(img, style.BUTTON) != [], "READY and a button")
    assert ready.std() > 20, "a drawn window, not an empty screen"
    # The only enabled plain button before any episode: Show tracking camera (Delete/Undo are disabled).
    (tracking_button,) = w.filled(ready, style.BUTTON)

    # Two good episodes while the cube is in view, early in the scene.
    def photograph() -> None:  # a second into the episode: the time on the REC bar runs
        rig.wait(lambda: rig.status()["elapsed_s"] >= 1.0, "a second of recording")
        rig.shot("recording", w.recording, "the red REC bar")

    good = [w.record(rig, meanwhile=photograph)]
    time.sleep(DEBOUNCE_S)  # a new press, not a bounce
    good.append(w.record(rig))
    for g in good:  # the scene began when the recorder built its devices, a few seconds ago
        assert w.verdict(g).passes, (f"{g}: a machine too loaded to record in real time (a stalled stream), or so "
                                    f"slow to start that the scene reached {out_at:.1f} s (the cube leaves the view)")
    st = rig.status()
    assert st["passed_at_location"] == 2 and st["count_at_location"] == 2

    # The third while the cube is out of view: the window says, in red, that it will be rejected.
    rig.wait(lambda: not rig.seen(), "the cube out of the tracking camera's view", timeout=out_at + WAIT_S)
    poor = w.record(rig)
    verdict = w.verdict(poor)
    assert verdict.status == quality.REJECT and verdict.tracked_share["right"] < 0.75, poor
    st = rig.status()
    assert st["passed_at_location"] == 2 and st["count_at_location"] == 3 and st["deletable"] == poor["episode_id"]
    verdict_shot = rig.shot("verdict", lambda img: w.idle(img) and w.text_pixels(img, style.LOST) > RED_TEXT_PX,
                            "READY and the card's red verdict")

    # Page Up asks; Page Up again is Yes.
    rig.pedal("Prior")
    rig.wait(lambda: bool(rig.windows(DELETE_TITLE)), "the delete question")
    rig.shot("delete-question")
    time.sleep(DEBOUNCE_S)
    rig.pedal("Prior")
    rig.wait(lambda: not rig.windows(DELETE_TITLE), "the delete question answered")
    rig.wait(lambda: rig.status()["count_at_location"] == 2, "the episode deleted")
    st = rig.status()
    assert st["passed_at_location"] == 2 and st["deletable"] == good[1]["episode_id"]
    assert st["last_episode"]["episode_id"] == good[1]["episode_id"]
    assert len(list((rig.data / "trash").glob(f"*/{poor['episode_id']}.mcap"))) == 1
    # The card now says which was deleted and shows the one before it, which is kept: no red text.
    deleted = rig.shot("deleted", lambda img: w.idle(img) and w.text_pixels(img, style.LOST) < RED_TEXT_PX / 3,
                       "the card without its red verdict")

    # Undo is a button (no pedal key undoes): the plain button that was not enabled before the delete.
    before = w.mask(verdict_shot, style.BUTTON, 2)
    new = [(x, y, w, h) for x, y, w, h in w.filled(deleted, style.BUTTON) if before[y:y + h, x:x + w].mean() < 0.2]
    assert len(new) == 1, f"one button enabled by the delete (Undo delete), found {new}"
    rig.click(w.centre(new[0]))
    rig.wait(lambda: rig.status()["count_at_location"] == 3, "the episode restored")
    assert rig.status()["deletable"] == poor["episode_id"] and rig.status()["passed_at_location"] == 2
    rig.shot("check-restored", lambda img: w.idle(img) and w.text_pixels(img, style.LOST) > RED_TEXT_PX,
             "the red verdict back")

    # A bounce: two presses 0.35 s apart (just past the debounce) save a too-short episode that
    # does not count.
    time.sleep(DEBOUNCE_S)
    rig.pedal("Next", "sleep", str(DEBOUNCE_S), "key", "Next")
    rig.wait(lambda: rig.status()["count_at_location"] == 4 and rig.status()["state"] == "idle", "the bounce saved")
    st = rig.status()
    assert st["passed_at_location"] == 2
    assert w.verdict(st["last_episode"]).reasons[0].startswith("too short"), st["last_episode"]

    # The pedal starts recording with a dropdown open.
    popups = w.viewable(rig)
    rig.click(COLLECTOR_LIST)
    rig.wait(lambda: len(w.viewable(rig)) > len(popups), f"the collector list opened by a click at {COLLECTOR_LIST}")
    time.sleep(DEBOUNCE_S)
    rig.pedal("Next")
    w.state(rig, "recording")
    rig.wait(lambda: len(w.viewable(rig)) == len(popups), "the dropdown closed by the pedal")
    assert rig.status()["collector"] == "alice"

    # The tracking view (its button found before any episode) over the window, the REC bar in it.
    rig.click(w.centre(tracking_button))
    rig.wait(lambda: bool(rig.windows(VIEW_TITLE)), "the tracking view")
    view = rig.shot("tracking-view", lambda img: w.recording(img) and w.colours(img) > 5000,
                    "the REC bar and the camera's picture in the tracking view")
    (close,) = w.filled(view, style.BUTTON)  # its Close: the only plain button on the screen now
    rig.click(w.centre(close))
    rig.wait(lambda: not rig.windows(VIEW_TITLE), "the tracking view closed")

    # Closing the window while recording asks, and the episode goes on meanwhile.
    for _ in range(4):  # one close message in ~15 runs under load went unanswered: ask again, as a person would
        rig.close_window(window)
        end = time.monotonic() + 5.0
        while not rig.windows(CLOSE_TITLE) and time.monotonic() < end:
            time.sleep(0.05)
        if rig.windows(CLOSE_TITLE):
            break
    rig.wait(lambda: bool(rig.windows(CLOSE_TITLE)),
             f"the close question (windows on the screen: {w.viewable(rig, names=True)})", timeout=1.0)
    rig.shot("close-question")
    assert rig.status()["state"] == "recording" and rig.windows(TITLE) == [window]

    send_command(rig.sock, "stop")  # cleaning up, not part of the loop
    assert send_command(rig.sock, "quit")["ok"]
    assert rig.proc.wait(WAIT_S) == 0
    for name, img in rig.shots.items():
        assert img.std() > 20, f"{name}: a drawn window, not an empty screen"
    if os.environ.get("DEXWILD_UPDATE_DOCS") == "1":
        w.save_docs(list(rig.shots), rig.folder)


def test_the_upload_line_follows_an_episode_to_the_server(start_gui, tmp_path):
    """The rig's uploader (in the recorder process) sends the episode the pedal recorded to the real
    ingest server on loopback, over a slow link so that the window shows it under way."""
    pytest.importorskip("uvicorn")  # the server extra
    from tests.upload_helpers import TOKEN, LiveServer
    from trainer.store import RawStore

    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    token.chmod(0o600)
    with LiveServer(tmp_path / "server-store") as server:
        # 8 Mbit/s: the episode (a few MB) takes seconds; a long scan interval: the stop makes it look.
        rig = start_gui(f"\nupload:\n  server_url: {server.url}\n  token_file: {token}\n  chunk_mib: 1\n"
                        "  bandwidth_limit_mbps: 8\n  scan_interval_s: 600\n  poll_interval_s: 0.1\n  min_free_gib: 0\n")
        w.ready(rig)

        def upload() -> dict:
            view = send_command(rig.sock, "gui_poll")["upload"]  # no question is open: no pedal action waits
            assert view is not None, "the rig's uploader is not configured"
            return view

        rig.wait(lambda: upload()["phase"] == "done", "the uploader idle, nothing to send")
        episode = w.record(rig)["episode_id"]

        def under_way(v: dict) -> bool:  # a quarter sent at least: a line with figures to read
            return v["phase"] == "uploading" and v["bytes_done"] >= 0.25 * v["bytes_total"] > 0

        rig.wait(lambda: under_way(upload()), "the upload under way")
        time.sleep(0.3)  # the window redraws at 10 Hz
        rig.shot("upload", lambda img: upload()["phase"] == "uploading", "the upload still under way")
        rig.wait(lambda: upload()["phase"] == "done" and upload()["done"] == 1, "the upload done")
        assert [e.episode_id for e in RawStore(server.store).episodes()] == [episode]
        assert send_command(rig.sock, "quit")["ok"]
        assert rig.proc.wait(WAIT_S) == 0
    assert rig.shots["upload"].std() > 20, "a drawn window, not an empty screen"
    if os.environ.get("DEXWILD_UPDATE_DOCS") == "1":
        w.save_docs(list(rig.shots), rig.folder)


def test_the_collector_page_shows_every_screenshot_and_each_is_small():
    import re

    page = (REPO / "docs" / "COLLECTOR.md").read_text()
    linked = re.findall(r"!\[[^\]]*\]\(collector/([\w-]+)\.png\)", page)
    assert sorted(linked) == sorted(SHOTS), "docs/COLLECTOR.md shows each screenshot the tests take, once"
    for name in SHOTS:
        path = DOCS / f"{name}.png"
        assert path.exists(), f"{path} is missing: run DEXWILD_UPDATE_DOCS=1 pytest {Path(__file__).name}"
        assert path.stat().st_size < DOC_IMAGE_BYTES, f"{path}: {path.stat().st_size} bytes"
        img = cv2.imread(str(path))
        assert img is not None and img.shape[:2] == SCREEN[::-1] and img.std() > 20, path
