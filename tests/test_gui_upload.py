"""The uploader runs in the recorder process and the window shows it: a real `dexwild record` process
(simulated rig, real time) with an `upload:` section, the real ingest server under uvicorn on
loopback, and the real window (offscreen Qt) attached over the control socket.

Episodes are recorded by clicking the window's START/STOP; what the upload panel shows is read from
the widget; what the server stores is compared byte for byte with the files on the rig.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import pytest
from PySide6.QtCore import Qt

from app.config import load_rig_config
from app.gui import gui_settings
from recorder.control import ControlError, send_command
from recorder.messages import UploadView
from recorder.remote import RemoteClient
from tests.conftest import CONFIGS, REPO
from ui.main_window import MainWindow
from ui.upload_panel import NOT_CONFIGURED, RETRY_MIN_PX, UploadPanel

pytest.importorskip("uvicorn")  # the server extra
from tests.upload_helpers import TOKEN, LiveServer  # the ingest app under uvicorn
from trainer.store import RawStore

ENV = os.environ | {"QT_QPA_PLATFORM": "offscreen", "PYTHONUNBUFFERED": "1"}
WAIT_MS = 30_000  # generous: conditions are waited for, never timed


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rig_text(upload: str) -> str:
    """The simulated single-hand rig recording into `d`, its tracking camera smaller (less CPU; the
    episodes stay a few MB), with `upload` as its upload: section ("" for none)."""
    text = (CONFIGS / "sim-single.yaml").read_text()
    for old, new in (("data_root: ../data/sim-single", "data_root: d"),
                     ("resolution: [1280, 720]", "resolution: [640, 360]")):
        assert old in text
        text = text.replace(old, new)
    return text + upload


def _upload_section(port: int, **extra: object) -> str:
    # A slow link (16 Mbit/s) so the window sees the upload under way; a long scan interval, so only
    # the recorder's own word (a stop) makes the uploader look at once.
    fields = dict(server_url=f"http://127.0.0.1:{port}", token_file="token", chunk_mib=1, bandwidth_limit_mbps=16,
                  connect_timeout_s=2, read_timeout_s=5, backoff_base_s=0.2, backoff_max_s=1, scan_interval_s=600,
                  poll_interval_s=0.1, min_free_gib=0) | extra
    return "\nupload:\n" + "".join(f"  {k}: {v}\n" for k, v in fields.items())


@dataclass
class Rig:
    config: Path
    data: Path
    sock: Path
    token: Path
    proc: subprocess.Popen
    log: Path


@pytest.fixture
def start_rig(tmp_path) -> Iterator[Callable[[str, str], Rig]]:
    """Starts the recorder process of a rig config (its upload: section given) with a token file
    (mode 0600); each one is told to quit at the end, and killed if it does not."""
    started: list[Rig] = []

    def start(upload: str, token: str = TOKEN, token_mode: int = 0o600) -> Rig:
        config = tmp_path / "rig.yaml"
        config.write_text(_rig_text(upload))
        token_file = tmp_path / "token"
        token_file.write_text(token + "\n")
        token_file.chmod(token_mode)
        data = tmp_path / "d"
        log = tmp_path / "recorder.log"
        with open(log, "ab") as out:
            proc = subprocess.Popen([sys.executable, "-m", "app", "record", "--config", str(config), "--no-stdin"],
                                    cwd=REPO, env=ENV, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        rig = Rig(config, data, data / "control.sock", token_file, proc, log)
        started.append(rig)
        return rig

    yield start
    for rig in started:
        try:
            send_command(rig.sock, "quit", 5.0, retry_s=1.0)
            rig.proc.wait(20)
        except (ControlError, subprocess.TimeoutExpired):
            rig.proc.send_signal(signal.SIGKILL)
            rig.proc.wait(10)


@pytest.fixture
def servers() -> Iterator[list[LiveServer]]:
    live: list[LiveServer] = []
    yield live
    for s in live:
        s.stop()


def _window(qtbot, rig: Rig) -> MainWindow:
    """The collector's window attached to the rig's recorder, once every device delivers."""
    def answers() -> bool:
        try:
            st = send_command(rig.sock, "status", 5.0, retry_s=1.0)["status"]
            return all(d["state"] == "ok" for d in st["devices"])
        except ControlError:
            assert rig.proc.poll() is None, f"the recorder ended: {rig.log.read_text()[-2000:]}"
            return False

    qtbot.waitUntil(answers, timeout=WAIT_MS)
    client = RemoteClient(rig.sock)
    client.connect()
    window = MainWindow(client, gui_settings(load_rig_config(rig.config)), session_from_recorder=True)
    qtbot.addWidget(window)
    window.show()
    return window


def _record(qtbot, window: MainWindow, seconds: float = 0.8) -> str:
    """One episode, started and stopped with the window's button; its id."""
    before = window.last_status.last_episode
    qtbot.mouseClick(window.start_stop, Qt.LeftButton)
    qtbot.waitUntil(lambda: window.last_status.state == "recording" and window.last_status.elapsed_s >= seconds,
                    timeout=WAIT_MS)
    qtbot.mouseClick(window.start_stop, Qt.LeftButton)
    qtbot.waitUntil(lambda: window.last_status.state == "idle" and window.last_status.last_episode is not None
                    and window.last_status.last_episode != before, timeout=WAIT_MS)
    return window.last_status.last_episode.episode_id


def _until(qtbot, window: MainWindow, predicate: Callable[[], bool], seen: list[str] | None = None,
           heights: set[int] | None = None) -> None:
    """Wait (redraws going on) until `predicate()`; the panel's lines shown meanwhile go into `seen`,
    the window's least height into `heights`."""
    def check() -> bool:
        if seen is not None and (not seen or seen[-1] != window.upload_panel.text()):
            seen.append(window.upload_panel.text())
        if heights is not None:
            heights.add(window.minimumSizeHint().height())
        return predicate()

    qtbot.waitUntil(check, timeout=WAIT_MS)


def _stored(server: LiveServer) -> dict[str, bytes]:
    return {e.episode_id: e.path.read_bytes() for e in RawStore(server.store).episodes()}


def _local(rig: Rig, episode_id: str) -> bytes:
    (path,) = rig.data.glob(f"*/{episode_id}.mcap")
    return path.read_bytes()


def test_episodes_recorded_in_the_window_are_uploaded_and_stored_byte_identical(qtbot, tmp_path, start_rig, servers):
    server = LiveServer(tmp_path / "server-store")
    servers.append(server)
    rig = start_rig(_upload_section(server.port))
    window = _window(qtbot, rig)
    panel = window.upload_panel
    _until(qtbot, window, lambda: panel.phase == "done")
    assert panel.text() == "Upload: nothing to upload yet"

    first = _record(qtbot, window)
    qtbot.mouseClick(window.start_stop, Qt.LeftButton)  # the second episode starts while the first uploads
    seen: list[str] = []
    _until(qtbot, window, lambda: window.last_status.state == "recording" and panel.phase == "queued", seen)
    assert "paused while recording" in panel.text(), "no upload while an episode records"
    qtbot.waitUntil(lambda: window.last_status.elapsed_s >= 0.8, timeout=WAIT_MS)
    qtbot.mouseClick(window.start_stop, Qt.LeftButton)
    qtbot.waitUntil(lambda: window.last_status.state == "idle", timeout=WAIT_MS)
    second = window.last_status.last_episode.episode_id
    assert second != first

    heights: set[int] = set()
    _until(qtbot, window, lambda: panel.phase == "done" and panel.view.done == 2, seen, heights)
    uploading = [line for line in seen if line.startswith("Uploading episode")]
    assert uploading, f"the window never showed the upload under way: {seen}"
    assert any(" of 2: " in line and "B/s" in line for line in uploading), uploading
    assert panel.text() == "Upload: done, 2 episodes uploaded"
    assert panel.bar.isHidden() and panel.retry.isHidden()
    assert max(heights) <= 480, "the progress bar keeps the window on the rig's 800x480 screen"

    stored = _stored(server)
    assert sorted(stored) == sorted([first, second])
    for episode_id, data in stored.items():
        assert data == _local(rig, episode_id), f"{episode_id} differs on the server"

    # Deleted by the pedal's path (not the window): the uploader hears of it at once (its own scan
    # is 10 minutes away) and the server moves the episode out of its raw store.
    assert send_command(rig.sock, "delete_last")["result"] == second
    _until(qtbot, window, lambda: panel.view.done == 1 and second not in _stored(server))
    assert panel.text() == "Upload: done, 1 episode uploaded" and list(_stored(server)) == [first]


def test_token_file_problems_show_in_plain_words_and_retry_now_uploads_once_fixed(qtbot, tmp_path, start_rig, servers):
    server = LiveServer(tmp_path / "server-store")
    servers.append(server)
    # A token file every user can read: the uploader does not start, the recorder records regardless.
    rig = start_rig(_upload_section(server.port), token="dw_" + "ff" * 20, token_mode=0o644)
    window = _window(qtbot, rig)
    panel = window.upload_panel
    _until(qtbot, window, lambda: panel.phase == "failed")
    assert "is readable by every user; run: chmod 600" in panel.text(), panel.text()
    episode = _record(qtbot, window, 0.3)

    rig.token.chmod(0o600)  # private now, but the token is wrong: the server refuses it
    qtbot.mouseClick(panel.retry, Qt.LeftButton)
    _until(qtbot, window, lambda: panel.text().startswith("Upload failed: server refused the token"))
    assert panel.retry.isVisible() and panel.retry.height() >= RETRY_MIN_PX
    assert panel.retry.focusPolicy() == Qt.NoFocus
    assert window.minimumSizeHint().height() <= 480, "Retry now keeps the window on the rig's 800x480 screen"
    assert _stored(server) == {}

    rig.token.write_text(TOKEN + "\n")
    qtbot.mouseClick(panel.retry, Qt.LeftButton)
    _until(qtbot, window, lambda: panel.phase == "done" and panel.view.done == 1)
    assert _stored(server) == {episode: _local(rig, episode)}


def test_no_server_shows_not_reachable_then_retry_now_uploads_once_it_runs(qtbot, tmp_path, start_rig, servers):
    port = _free_port()
    # A long backoff: within the test only Retry now brings the upload back.
    rig = start_rig(_upload_section(port, backoff_base_s=300, backoff_max_s=600))
    window = _window(qtbot, rig)
    panel = window.upload_panel
    episode = _record(qtbot, window, 0.3)

    _until(qtbot, window, lambda: panel.phase == "failed")
    assert panel.text().startswith("Upload failed: server not reachable (connection to 127.0.0.1:"), panel.text()
    assert "trying again in" in panel.text()

    server = LiveServer(tmp_path / "server-store", port=port)
    servers.append(server)
    qtbot.mouseClick(panel.retry, Qt.LeftButton)
    _until(qtbot, window, lambda: panel.phase == "done" and panel.view.done == 1)
    assert _stored(server) == {episode: _local(rig, episode)}


def test_without_an_upload_section_the_panel_says_not_configured(qtbot, start_rig):
    rig = start_rig("")
    window = _window(qtbot, rig)
    _record(qtbot, window, 0.2)
    assert window.upload_panel.text() == NOT_CONFIGURED
    assert window.upload_panel.phase is None and window.upload_panel.retry.isHidden()
    reply = send_command(rig.sock, "upload_retry")
    assert not reply["ok"] and "no uploader is configured" in reply["error"]
    assert send_command(rig.sock, "gui_poll")["upload"] is None


def _view(phase: str, **kw) -> UploadView:
    return UploadView(phase, **kw)


def test_the_panel_says_each_state_in_plain_words(qtbot):
    panel = UploadPanel()  # Retry now inline, as a panel on its own lays it out
    qtbot.addWidget(panel)
    panel.show()
    cases = [
        (None, NOT_CONFIGURED, False, False),
        (_view("done"), "Upload: nothing to upload yet", False, False),
        (_view("queued", queued=2, paused="recording"), "Upload: 2 episodes queued, paused while recording", False, False),
        (_view("uploading", uploading=1, queued=1, batch_episodes=2, batch_done=1, bytes_total=8_000_000,
               bytes_done=6_000_000, rate_bps=450_000.0),
         "Uploading episode 2 of 2: 6.0 MB of 8.0 MB (75%), 450 kB/s", True, False),
        (_view("failed", error="no network (cannot resolve ingest.lab)", queued=1, retry_in_s=12.4),
         "Upload failed: no network (cannot resolve ingest.lab); trying again in 12 s", False, True),
        (_view("failed", error="server refused the token", failed=3),
         "Upload failed: server refused the token; 3 episodes waiting for Retry now", False, True),
        (_view("elsewhere", error="not uploading: the data root is in use by uploader pid 12"),
         "Upload: done by another uploader on this computer (not uploading: the data root is in use by uploader pid 12)",
         False, False),
        (_view("unconfirmed", uploading=2, unconfirmed=2),
         "Upload: 2 episodes sent, unconfirmed (not a dexwild server); kept on this computer", False, False),
        (_view("done", done=1), "Upload: done, 1 episode uploaded", False, False),
    ]
    for view, text, bar, retry in cases:
        panel.show_view(view)
        assert (panel.text(), panel.bar.isVisible(), panel.retry.isVisible()) == (text, bar, retry), view
    panel.show_view(cases[3][0])
    assert panel.bar.value() == 750


def test_an_upload_view_from_the_socket_is_checked():
    view = UploadView("uploading", uploading=1, bytes_total=10, bytes_done=5, rate_bps=2.5)
    assert UploadView.from_dict(view.to_dict() | {"added_by_a_newer_recorder": 1}) == view
    for bad in ({"phase": "sending"}, {"phase": "done", "queued": "3"}, {"phase": "done", "rate_bps": True}, ["done"]):
        with pytest.raises(ValueError, match="^not an upload state"):
            UploadView.from_dict(bad)
