"""The control socket under abuse: real Unix sockets, a real recorder with simulated devices, real
threads. Nobody else may use it, and nothing a client does may stall the recording."""
from __future__ import annotations

import base64
import json
import os
import re
import socket
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.config import load_rig_config
from recorder.timed import wait_until_ready
from app.wiring import build_recorder
from devices.base import Device, Reading, TopicInfo
from contract.health import DeviceHealth
from devices.runner import DeviceRunner
from contract.samples import Skeleton
from contract import topics
from recorder.control import MAX_LINE, ControlError, ControlServer, perform, send_command
from recorder.messages import RecorderInfo, RecorderStatus, tracking_from_dict
from recorder.recorder import Recorder
from recorder.trigger_dispatch import TriggerDispatch
from recorder.triggers import TriggerMap
from recorder.window_commands import WindowLink, recorder_info
from tests.conftest import CONFIGS, official_messages
from tests.helpers import virtual_recorder


def _recorder(tmp_path: Path) -> tuple[Recorder, Path]:
    rig = load_rig_config(CONFIGS / "sim-single.yaml", tmp_path / "data")
    rig.data_root.mkdir(parents=True, exist_ok=True)
    return build_recorder(rig), rig.recorder.control_socket


@pytest.fixture
def served(tmp_path) -> Iterator[tuple[ControlServer, Path]]:
    """A control server on a real (not opened) recorder: enough for replies that need no devices."""
    rec, path = _recorder(tmp_path)
    server = ControlServer(path, rec, lambda: None, idle_timeout_s=0.5)
    server.start()
    yield server, path
    server.stop()


def _connect(path: Path, timeout: float = 5.0) -> socket.socket:
    """A client connection that waits its turn while the listen backlog is full."""
    deadline = time.monotonic() + timeout
    while True:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(timeout)
        try:
            s.connect(str(path))
            return s
        except BlockingIOError:
            s.close()
            if time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def _read_to_eof(s: socket.socket) -> bytes:
    """Everything the server sent before hanging up (a hang-up with our data unread reads as a reset)."""
    buf = b""
    try:
        while chunk := s.recv(65536):
            buf += chunk
    except ConnectionResetError:
        pass
    return buf


def _ask(s: socket.socket, request: bytes) -> dict:
    s.sendall(request)
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = s.recv(65536)
        assert chunk, "the server closed the connection without answering"
        buf += chunk
    return json.loads(buf)


def test_socket_is_0600_under_umask_000(tmp_path):
    rec, path = _recorder(tmp_path)
    old = os.umask(0o000)
    try:
        server = ControlServer(path, rec, lambda: None)
        server.start()
    finally:
        os.umask(old)
    try:
        mode = os.stat(path).st_mode
        assert stat.S_ISSOCK(mode) and stat.S_IMODE(mode) == 0o600
        assert not [p for p in path.parent.iterdir() if p.name.startswith(".") and p.is_dir()], "no staging folder left"
        assert send_command(path, "status")["ok"]
    finally:
        server.stop()
    assert not path.exists()


def test_a_live_socket_is_not_taken_over_and_a_stale_one_is(tmp_path):
    rec, path = _recorder(tmp_path)
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # what a recorder that was killed leaves behind
    first = ControlServer(path, rec, lambda: None)
    first.start()
    try:
        with pytest.raises(ControlError, match="another recorder is already running"):
            ControlServer(path, rec, lambda: None).start()
        assert send_command(path, "status")["ok"], "the first server still owns the socket"
    finally:
        first.stop()


def test_request_line_is_capped(served):
    server, path = served
    with _connect(path) as s:  # exactly the cap is still a request
        pad = MAX_LINE - len(json.dumps({"cmd": "status", "pad": ""}))
        line = json.dumps({"cmd": "status", "pad": "x" * pad}).encode()
        assert len(line) == MAX_LINE
        assert _ask(s, line + b"\n")["ok"]
    with _connect(path) as s:
        try:
            s.sendall(b"x" * (16 << 20))  # 16 MiB: the server must stop reading long before
        except (BrokenPipeError, ConnectionResetError):
            pass  # it answered and hung up while we were still sending
        assert json.loads(_read_to_eof(s)) == {"ok": False, "error": "request line longer than 65536 bytes"}
    assert send_command(path, "status")["ok"]


def test_deeply_nested_json_gets_an_error_reply(served):
    server, path = served
    with _connect(path) as s:
        reply = _ask(s, b"[" * (MAX_LINE - 1) + b"\n")  # as deep as the line cap allows
        assert reply["ok"] is False and "nested too deeply" in reply["error"]
        assert _ask(s, b'{"cmd": "status"}\n')["ok"], "the connection is still served"
    with _connect(path) as s:
        reply = _ask(s, b"[" * 100_000 + b"\n")  # longer than the cap: refused before parsing
        assert reply == {"ok": False, "error": "request line longer than 65536 bytes"}


def test_idle_connection_is_closed_after_the_idle_timeout(served):
    server, path = served
    with _connect(path) as s:
        assert _ask(s, b'{"cmd": "status"}\n')["ok"]
        assert _read_to_eof(s) == b"", "closed by the server (not by the client's 5 s timeout)"
    with _connect(path) as s:  # and its slot is free again
        assert _ask(s, b'{"cmd": "status"}\n')["ok"]


def test_concurrent_commands_all_succeed(tmp_path):
    rec, path = _recorder(tmp_path)
    server = ControlServer(path, rec, lambda: None)  # the default cap and idle timeout
    server.start()
    n = 50
    barrier = threading.Barrier(n)
    replies: list[dict] = []
    errors: list[Exception] = []

    def call() -> None:
        barrier.wait()
        try:
            replies.append(send_command(path, "status"))
        except Exception as e:
            errors.append(e)

    idle = [_connect(path) for _ in range(server.max_connections)]  # every slot taken
    threads = [threading.Thread(target=call) for _ in range(n)]
    try:
        for t in threads:
            t.start()
        deadline = time.monotonic() + 10.0
        while server.refused < n and time.monotonic() < deadline:
            time.sleep(0.01)
        assert server.refused >= n, "every caller was told busy at least once"
        for s in idle:  # the slots free up: the callers, retrying, get through in turn
            s.close()
        for t in threads:
            t.join(30)
    finally:
        for s in idle:
            s.close()
        server.stop()
    assert not errors, errors[:3]
    assert len(replies) == n and all(r["ok"] for r in replies)


def test_connections_beyond_the_cap_are_refused_and_streams_lose_nothing(tmp_path):
    cap, n = 8, 300
    rec, path = _recorder(tmp_path)
    rec.open()
    server = ControlServer(path, rec, lambda: None, max_connections=cap, idle_timeout_s=2.0)
    clients: list[socket.socket] = []
    try:
        server.start()
        assert wait_until_ready(rec, 10.0), f"devices not ready: {rec.status().devices}"
        t0 = time.monotonic()
        rec.start()
        clients = [_connect(path) for _ in range(n)]  # held open, idle, while recording
        reply = send_command(path, "status")  # waits (retrying) until an idle slot times out
        assert reply["ok"] and reply["status"]["state"] == "recording"
        time.sleep(max(0.0, 3.0 - (time.monotonic() - t0)))
        summary = rec.stop()
        answers = [_read_to_eof(c) for c in clients]
    finally:
        for c in clients:
            c.close()
        server.stop()
        rec.close()
    busy = json.dumps({"ok": False, "error": f"busy: {cap} connections open"}).encode() + b"\n"
    assert answers.count(busy) == n - cap and answers.count(b"") == cap, "the first ones idled out, the rest were busy"
    assert summary.drops == 0  # nothing the devices delivered was lost while the socket was flooded
    counts: dict[str, int] = {}
    for topic, _, _, _ in official_messages(rec.store.root / rec.session / summary.file):
        counts[topic] = counts.get(topic, 0) + 1
    rates = {t.topic: t.rate_hz for r in rec.runners for t in r.device.topics()}
    streams = {t for t, hz in rates.items() if hz > 0}  # latched topics are written once
    assert streams <= set(counts), "every stream is in the episode"
    # How long the streams' largest gaps are under the flood is a timing figure, measured by
    # benchmarks/bench_control_flood.py rather than asserted here (a loaded test machine stalls
    # device threads by itself).


class StallingGlove(Device):
    """A test device: 100 readings a second, except one read that stalls for half a second."""

    name = "stalling"

    def __init__(self, sample: Skeleton) -> None:
        self.reads = 0
        self.sample = sample

    def topics(self) -> list[TopicInfo]:
        return [TopicInfo("/test/skeleton", Skeleton, 100.0)]

    def open(self) -> None:
        pass

    def read(self) -> list[Reading]:
        self.reads += 1
        time.sleep(0.5 if self.reads == 20 else 0.01)
        return [Reading("/test/skeleton", self.sample)]


def test_a_stall_shows_in_health_and_on_the_tile(qtbot):
    from ui.widgets import DeviceTile

    sample = Skeleton(np.zeros((25, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (25, 1)), "wrist")
    runner = DeviceRunner(StallingGlove(sample), lambda device, reading, now: None)
    runner.start()
    try:
        deadline = time.monotonic() + 10.0
        while runner.health().max_gap_ms < 450 and time.monotonic() < deadline:
            time.sleep(0.05)
        health = runner.health()
    finally:
        runner.stop()
    assert health.max_gap_ms >= 450, health
    tile = DeviceTile("right_glove")
    qtbot.addWidget(tile)
    tile.update_health(health)
    text = tile.rate_label.text().replace("\u00a0", " ")
    assert re.fullmatch(r"\d+ / 100 Hz · gap \d+ ms", text), text
    steady = DeviceHealth("right_glove", "ok", True, 60.0, 60.0, 0.01, 0, "", max_gap_ms=40.0)
    tile.update_health(steady)
    assert tile.rate_label.text() == "60 / 60 Hz", "a normal frame interval is not a gap"
    tile.update_health(DeviceHealth(**{**steady.__dict__, "max_gap_ms": 1630.0}))
    tile.show()
    assert tile.rate_label.text().replace("\u00a0", " ") == "60 / 60 Hz · gap 1.6 s"
    assert tile.width() <= 120


def test_quiet_clients_cannot_lock_commands_out(tmp_path):
    """Clients that connect and never speak hold every slot; with the default 30 s idle timeout a
    command still gets through, because the connection idle longest makes room for it."""
    rec, path = _recorder(tmp_path)
    server = ControlServer(path, rec, lambda: None)  # defaults: 8 slots, 30 s idle timeout
    server.start()
    quiet = [_connect(path) for _ in range(8)]
    try:
        time.sleep(0.2)
        reply = send_command(path, "status")  # it gives up after 5 s: long before the 30 s idle timeout
        assert reply["ok"], reply
        assert server.evicted >= 1
        evicted = 0
        for s in quiet:
            s.settimeout(0.3)
            try:
                evicted += s.recv(1) == b""  # closed by the server
            except TimeoutError:
                pass
        assert evicted == server.evicted
    finally:
        for s in quiet:
            s.close()
        server.stop()


# ---- the commands of a window in another process (recorder/window_commands.py) -----------------
@pytest.fixture
def window_served(tmp_path) -> Iterator[tuple[Recorder, Path, TriggerDispatch]]:
    """An opened recorder (live clock, simulated devices, every one delivering) whose socket serves
    a window: its trigger keys through the recorder's TriggerMap and dispatch, as `dexwild record` does."""
    rec, path = _recorder(tmp_path)
    lines: list[str] = []
    dispatch = TriggerDispatch(lambda a: perform(rec, a), lambda: None, lines.append)
    keys = TriggerMap({"page_down": "toggle", "page_up": "delete_last"}, 0.3, dispatch.dispatch, rec.clock.mono_ns)
    link = WindowLink(on_key=keys.press, on_poll=dispatch.window_polled, palm_rotations={"/right/palm/thumb/image": 180},
                      trigger_keys={"page_down": "toggle", "page_up": "delete_last"})
    server = ControlServer(path, rec, lambda: None, window=link)
    server.start()
    rec.open()
    try:
        assert wait_until_ready(rec, 10.0), f"devices not ready: {rec.status().devices}"
        yield rec, path, dispatch
    finally:
        server.stop()
        rec.close()


def test_latest_sends_whole_camera_frames_newer_than_asked_and_nothing_else(window_served):
    rec, path, _ = window_served
    asked = [topics.TRACKING_IMAGE, "/right/palm/thumb/image", "/right/glove/skeleton", "/no/such/topic"]
    with _connect(path) as s:  # the raw reply: one JSON line, far longer than a request may be
        s.sendall(json.dumps({"cmd": "latest", "topics": asked}).encode() + b"\n")
        raw = b""
        while not raw.endswith(b"\n"):
            chunk = s.recv(1 << 20)
            assert chunk
            raw += chunk
    assert len(raw) > 2 * MAX_LINE and raw.count(b"\n") == 1
    reply = send_command(path, "latest", topics=asked)
    assert reply["ok"] and set(reply["result"]) == {topics.TRACKING_IMAGE, "/right/palm/thumb/image"}
    frames = {t: cv2.imdecode(np.frombuffer(base64.b64decode(v["jpeg"]), np.uint8), cv2.IMREAD_COLOR)
              for t, v in reply["result"].items()}
    assert frames[topics.TRACKING_IMAGE].shape == (720, 1280, 3) and frames["/right/palm/thumb/image"].shape == (240, 320, 3)
    since = {t: v["log_time_ns"] for t, v in reply["result"].items()}
    again = send_command(path, "latest", topics=asked, since={**since, "/right/palm/thumb/image": 2**62})
    assert "/right/palm/thumb/image" not in again["result"], "nothing newer than `since`"
    deadline = time.monotonic() + 5.0
    while topics.TRACKING_IMAGE not in again["result"] and time.monotonic() < deadline:
        again = send_command(path, "latest", topics=asked, since=since)
    assert again["result"][topics.TRACKING_IMAGE]["log_time_ns"] > since[topics.TRACKING_IMAGE]
    bad = send_command(path, "latest", topics=asked, since={topics.TRACKING_IMAGE: "yesterday"})
    assert bad["ok"] is False and bad["error"].startswith("bad arguments for 'latest'")


def test_info_and_tracking_describe_the_recorder_to_a_window(window_served):
    rec, path, _ = window_served
    info = RecorderInfo.from_dict(send_command(path, "info")["result"])
    assert info == recorder_info(rec, {"/right/palm/thumb/image": 180}, {"page_down": "toggle", "page_up": "delete_last"})
    assert info.pid == os.getpid() and info.devices == tuple(d.name for d in rec.devices) and info.has_tracking
    assert set(info.image_topics) == {topics.TRACKING_IMAGE, "/right/palm/thumb/image", "/right/palm/pinky/image"}
    deadline = time.monotonic() + 5.0
    while (state := tracking_from_dict(send_command(path, "tracking")["result"])).frame_age_s is None:
        assert time.monotonic() < deadline, "the live cube check never analysed a frame"
        time.sleep(0.05)
    assert set(state.seen) == {"right"} and all(isinstance(k, int) and len(c) == 4 for k, c in state.corners.items())


def test_window_keys_are_debounced_like_the_pedal_and_delete_last_waits_for_the_window(window_served):
    rec, path, dispatch = window_served
    assert send_command(path, "key", key="page_up")["result"] == "delete_last"  # no window yet: done at once
    assert "no episode recorded" in rec.status().message
    poll = send_command(path, "gui_poll")
    assert poll["ok"] and poll["pending"] == [] and RecorderStatus.from_dict(poll["status"]).state == "idle"
    reply = send_command(path, "key", key="page_down")
    assert reply["result"] == "toggle" and reply["status"]["state"] == "recording", "performed at once"
    assert send_command(path, "key", key="page_down")["result"] is None, "a bounce"
    assert send_command(path, "key", key="x")["result"] is None, "not a trigger key"
    time.sleep(0.5)
    assert send_command(path, "key", key="page_down")["status"]["state"] == "idle"
    episode = rec.status().deletable
    send_command(path, "gui_poll")  # a window is attached now
    assert send_command(path, "key", key="page_up")["result"] == "delete_last"
    assert rec.status().deletable == episode, "left for the window, which asks first"
    assert send_command(path, "gui_poll")["pending"] == ["delete_last"]
    assert send_command(path, "gui_poll")["pending"] == []
    assert dispatch.window_attached()
    assert send_command(path, "key")["error"].startswith("bad arguments for 'key'")


def test_a_socket_without_a_window_link_refuses_keys_and_polls_with_nothing_pending(served):
    _, path = served
    reply = send_command(path, "key", key="page_down")
    assert reply["ok"] is False and reply["error"] == "this recorder takes no trigger keys"
    assert send_command(path, "gui_poll")["pending"] == []


def test_a_status_survives_json_both_ways(tmp_path):
    """RecorderStatus.from_dict inverts to_dict after JSON, nested records included: devices, the
    last episode with its tracked share, the live cube check with its marker corners."""
    rig = load_rig_config(CONFIGS / "sim-single.yaml", tmp_path / "data")
    with virtual_recorder(rig) as rec:
        assert wait_until_ready(rec)
        rec.start()
        rec.clock.sleep(1.0)
        rec.stop()
        rec.start()
        rec.clock.sleep(0.5)
        st = rec.status()  # virtual time stands still until this thread waits again
        assert st.last_episode is not None and st.tracking is not None and st.tracking.corners
        assert st.state == "recording" and st.devices
        back = RecorderStatus.from_dict(json.loads(json.dumps(st.to_dict())))
        assert back == st
        assert isinstance(next(iter(back.tracking.corners)), int) and isinstance(back.tracking.markers["right"], tuple)
        rec.stop()
    with pytest.raises(ValueError, match="not a recorder status"):
        RecorderStatus.from_dict({"state": "idle"})
    info = recorder_info(rec, {"/right/palm/thumb/image": 180}, {"d": "delete_last"})
    assert RecorderInfo.from_dict(json.loads(json.dumps(info.to_dict()))) == info


def test_a_stereo_cameras_right_eye_markers_survive_the_socket_encoding():
    """The tracking view draws both eyes' markers; JSON turns the int marker ids into strings."""
    from dataclasses import asdict

    from recorder.messages import tracking_from_dict
    from recorder.tracking_monitor import TrackingState

    state = TrackingState({"right": True}, {"right": (3, 5)}, 0.01, {"right": 0.9}, 8.0,
                          corners={3: [[1.0, 2.0]] * 4}, corners_right={5: [[1290.5, 2.0]] * 4})
    back = tracking_from_dict(json.loads(json.dumps(asdict(state))))
    assert back == state
