"""The recorder outlives its window: `dexwild gui` starts a recorder process (or attaches to the one
running) and is a client of its control socket. A window killed with SIGKILL while recording
leaves the episode recording, and it finishes complete; a new window attaches and shows the same
state; the recorder a window started ends by itself once idle with no window. Real processes, real
sockets, offscreen Qt, real episode files."""
from __future__ import annotations

import configparser
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterator

import pytest
from PySide6.QtCore import Qt

from app.config import load_rig_config
from app.gui import LOG_NAME, gui_settings, leave_recorder, recorder_command, spawn_recorder, wait_for_recorder
from contract.manifest import read_manifest
from recorder.control import ControlError, send_command
from recorder.lock import DataRootLock
from recorder.remote import RemoteClient
from tests.conftest import CONFIGS, REPO
from ui.card import short_id
from ui.main_window import MainWindow

ENV = os.environ | {"QT_QPA_PLATFORM": "offscreen", "PYTHONUNBUFFERED": "1"}
pytestmark = pytest.mark.realtime  # its recorder records in real time: run alone (pyproject.toml)


def _rig_file(tmp_path: Path) -> Path:
    """The simulated single-hand rig (real-time pacing) recording into tmp_path/d."""
    text = (CONFIGS / "sim-single.yaml").read_text()
    assert "data_root: ../data/sim-single" in text
    path = tmp_path / "rig.yaml"
    path.write_text(text.replace("data_root: ../data/sim-single", "data_root: d"))
    return path


def _wait(what: str, predicate: Callable[[], object], timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        assert time.monotonic() < deadline, f"not within {timeout_s:g} s: {what}"
        time.sleep(0.05)
    return value


def _ask(sock: Path, cmd: str, **args) -> dict | None:
    try:
        return send_command(sock, cmd, 5.0, retry_s=1.0, **args)
    except ControlError:
        return None


def _ended(pid: int) -> bool:
    """The process is gone or a zombie (it is not our child once its window died)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


@pytest.fixture
def pids(tmp_path) -> Iterator[list[int]]:
    """Every process a test starts is listed here and killed at the end, whatever happened; only
    while it is still ours (its command line names this test's folder: a pid can be reused)."""
    started: list[int] = []
    yield started
    for pid in started:
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                ours = str(tmp_path).encode() in f.read()
            if ours:
                os.kill(pid, signal.SIGKILL)
        except (FileNotFoundError, ProcessLookupError):
            pass


def _ready(sock: Path) -> dict:
    """The recorder's status once every device delivers."""
    def ok():
        reply = _ask(sock, "status")
        return reply and all(d["state"] == "ok" for d in reply["status"]["devices"]) and reply["status"]
    return _wait("every device delivering", ok)


def test_a_window_killed_while_recording_leaves_the_episode_recording_and_a_new_window_attaches(tmp_path, qtbot, pids):
    config = _rig_file(tmp_path)
    data = tmp_path / "d"
    sock = data / "control.sock"
    with open(tmp_path / "gui.err", "w") as err:
        gui = subprocess.Popen([sys.executable, "-m", "app", "gui", "--config", str(config)], cwd=REPO, env=ENV,
                               stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
    pids.append(gui.pid)
    info = _wait("the recorder the window started answers", lambda: (r := _ask(sock, "info")) and r["result"])
    recorder = info["pid"]
    pids.append(recorder)
    assert info["output"] == str(data / LOG_NAME), "a window names the log when the recorder stops"
    assert recorder != gui.pid and gui.poll() is None
    _ready(sock)
    episode = send_command(sock, "start")["result"]
    time.sleep(0.5)
    gui.send_signal(signal.SIGKILL)
    assert gui.wait(10) == -signal.SIGKILL

    partial = data / info["session"] / f"{episode}.mcap.partial"
    before = _ask(sock, "status")["status"]
    size = partial.stat().st_size
    time.sleep(1.0)
    after = _ask(sock, "status")["status"]
    assert after["state"] == "recording" and after["episode_id"] == episode, "the episode goes on without its window"
    assert after["elapsed_s"] > before["elapsed_s"] and partial.stat().st_size > size, "and data still arrives"
    stopped = send_command(sock, "stop")
    assert stopped["ok"] and stopped["result"] == episode
    manifest = read_manifest(partial.with_name(f"{episode}.json"))
    assert manifest.status == "complete" and not (data / info["session"] / partial.name).exists()
    assert manifest.duration_s >= 1.4
    rates = {"/right/palm/thumb/image": 60, "/right/palm/pinky/image": 60, "/tracking/image": 60, "/right/glove/skeleton": 120}
    for topic, hz in rates.items():
        expected = hz * manifest.duration_s
        count = manifest.topics[topic]["count"]
        assert abs(count - expected) <= 0.1 * expected + 3, (topic, count, expected)

    # A new window (in this process, on the remote client) attaches to the recorder and shows its state.
    assert send_command(sock, "set_session", collector="bob", location="Lab", task="toy_cleanup")["ok"]
    assert send_command(sock, "key", key="page_down")["result"] == "toggle"  # the clicker, through the recorder
    second = _ask(sock, "status")["status"]["episode_id"]
    assert second and second != episode
    client = RemoteClient(sock)
    client.connect()
    window = MainWindow(client, gui_settings(load_rig_config(config)), session_from_recorder=True)
    qtbot.addWidget(window)
    window.show()
    qtbot.waitUntil(lambda: window.indicator.recording is True, timeout=5000)
    assert window.last_status.episode_id == second and "REC" in window.indicator.text()
    assert (window.collector.currentText(), window.location.currentText(), window.task.currentText()) == \
        ("bob", "Lab", "toy_cleanup")
    assert list(window.tiles.tiles) == list(info["devices"]) and window.counter.text() == "0 / 100 at Lab"
    qtbot.waitUntil(lambda: all(v.shown > 0 for v in window.palm_views.values()), timeout=5000)  # previews over the socket
    qtbot.mouseClick(window.start_stop, Qt.LeftButton)
    qtbot.waitUntil(lambda: window.indicator.recording is False, timeout=10000)
    assert read_manifest(partial.with_name(f"{second}.json")).status == "complete"
    assert window.last_status.last_episode.episode_id == second and f"Last: {short_id(second)}" in window.last_label.text()
    window.close()

    # Idle, and no window polls: the recorder the first window started ends by itself.
    _wait("the recorder to quit by itself", lambda: _ended(recorder) and not sock.exists(), 20.0)
    log = (data / LOG_NAME).read_text()
    assert log.count("started by dexwild gui") == 1 and "not recording: quitting" in log


def test_a_closed_window_leaves_a_recording_going_and_ends_an_idle_recorder_it_started(tmp_path, capsys, pids):
    config = _rig_file(tmp_path)
    rig = load_rig_config(config)
    rig.data_root.mkdir()
    sock = rig.recorder.control_socket
    spawned = spawn_recorder(recorder_command(config, None, None, 1.0, False), rig.data_root / LOG_NAME)
    pids.append(spawned.proc.pid)
    client = RemoteClient(sock)
    try:
        assert wait_for_recorder(client, spawned) is None
        assert client.info.pid == spawned.proc.pid
        _ready(sock)
        episode = send_command(sock, "start")["result"]
    finally:
        client.close()
    leave_recorder(sock, spawned, config)  # the window closed while recording
    err = capsys.readouterr().err
    assert f"the recorder goes on recording {episode}" in err and "quits by itself afterwards" in err
    assert spawned.proc.poll() is None and _ask(sock, "status")["status"]["state"] == "recording"
    assert send_command(sock, "stop")["ok"]
    leave_recorder(sock, spawned, config)  # closed while idle: the recorder it started is told to quit
    assert spawned.proc.returncode == 0 and not sock.exists()
    assert "not recording: quitting" not in (rig.data_root / LOG_NAME).read_text(), "told to quit, not timed out"


def test_a_recorder_that_cannot_start_says_why_in_one_line(tmp_path, pids):
    config = _rig_file(tmp_path)
    rig = load_rig_config(config)
    rig.data_root.mkdir()
    with DataRootLock(rig.data_root, "recovery"):  # another program holds the data root, with no socket
        spawned = spawn_recorder(recorder_command(config, None, None, 1.0, False), rig.data_root / LOG_NAME)
        pids.append(spawned.proc.pid)
        why = wait_for_recorder(RemoteClient(rig.recorder.control_socket), spawned)
    assert why is not None and why.startswith(f"a recovery (pid {os.getpid()}") and "is using" in why
    assert "\n" not in why and spawned.proc.returncode == 2


def test_windows_attach_to_a_running_recorder_say_when_it_stops_and_reattach_when_it_is_back(tmp_path, qtbot, pids):
    """The recorder as a service (`dexwild record`, as the systemd unit runs it): `dexwild gui`
    attaches without starting one; when the recorder stops, a window says so and keeps running,
    and attaches by itself to the recorder that comes back; closing the window leaves it alone."""
    config = _rig_file(tmp_path)
    data = tmp_path / "d"
    sock = data / "control.sock"
    service = subprocess.Popen([sys.executable, "-m", "app", "record", "--config", str(config), "--no-stdin"],
                               cwd=REPO, env=ENV, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    pids.append(service.pid)
    lines: list[str] = []  # what the recorder prints, read as it comes (a full pipe would stall it)
    threading.Thread(target=lambda: lines.extend(service.stdout), daemon=True).start()
    _wait("the service's recorder answers", lambda: _ask(sock, "info"))
    with open(tmp_path / "gui.err", "w") as err:
        gui = subprocess.Popen([sys.executable, "-m", "app", "gui", "--config", str(config)], cwd=REPO, env=ENV,
                               stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
    pids.append(gui.pid)
    # Attached once the recorder leaves a delete-last for the window instead of doing it (pressed
    # further apart than the debounce time, or the recorder ignores the press).
    def attached() -> bool:
        send_command(sock, "key", key="page_up")
        time.sleep(0.4)
        return any("delete_last: passed to the window" in line for line in lines)

    _wait("the window attached", attached)

    client = RemoteClient(sock)
    client.connect()
    window = MainWindow(client, gui_settings(load_rig_config(config)), session_from_recorder=True)
    qtbot.addWidget(window)
    window.show()
    assert send_command(sock, "quit")["ok"]
    assert service.wait(20) == 0
    qtbot.waitUntil(lambda: window.indicator.text() == "NO RECORDER", timeout=5000)
    [banner] = [t for t in window.banners.texts if t.startswith("The recorder stopped")]
    assert "reconnects" in banner
    assert gui.poll() is None, "the window of a recorder it did not start stays, saying why"

    back = subprocess.Popen([sys.executable, "-m", "app", "record", "--config", str(config), "--no-stdin"],
                            cwd=REPO, env=ENV, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    pids.append(back.pid)
    qtbot.waitUntil(lambda: client.attach_count() == 2 and window.indicator.text() == "READY", timeout=30000)
    assert not any("recorder stopped" in t for t in window.banners.texts)
    assert client.info.pid == back.pid and window.last_status.state == "idle"
    window.close()
    gui.send_signal(signal.SIGTERM)
    assert gui.wait(20) == 0
    assert _ask(sock, "status")["ok"], "a window closed while idle leaves a recorder it did not start running"
    assert not (data / LOG_NAME).exists(), "no window started a recorder"
    assert send_command(sock, "quit")["ok"] and back.wait(20) == 0


def _ini(path: Path) -> configparser.ConfigParser:
    ini = configparser.ConfigParser(interpolation=None, strict=False)
    ini.optionxform = str  # systemd and desktop keys are case-sensitive
    ini.read_string(path.read_text())
    return ini


def test_the_shipped_unit_and_launcher_run_commands_that_exist_and_the_stop_signal_saves_the_episode(tmp_path, pids):
    """docs/install/: the unit's and the launcher's command lines are ones `dexwild` accepts, and
    the unit's KillSignal, sent to a recorder while it records, ends it with the episode complete."""
    from app.cli import build_parser

    unit = _ini(REPO / "docs" / "install" / "dexwild-recorder.service")
    argv = shlex.split(unit["Service"]["ExecStart"].replace("%h", str(tmp_path)))
    assert argv[0].endswith("/.venv/bin/dexwild") and argv[1] == "record"
    args = build_parser().parse_args(argv[1:])
    assert args.no_stdin and args.episodes is None and args.quit_when_unattached is None, "runs until stopped"
    assert unit["Service"]["Restart"] == "on-failure" and unit["Install"]["WantedBy"] == "default.target"
    desktop = _ini(REPO / "docs" / "install" / "dexwild.desktop")["Desktop Entry"]
    launch = shlex.split(desktop["Exec"].replace("@HOME@", str(tmp_path)))
    assert launch[0].endswith("/.venv/bin/dexwild") and build_parser().parse_args(launch[1:]).command == "gui"
    assert Path(launch[launch.index("--config") + 1]) == Path(argv[argv.index("--config") + 1]), "one rig.yaml"

    config = _rig_file(tmp_path)
    sock = tmp_path / "d" / "control.sock"
    proc = subprocess.Popen([sys.executable, "-m", "app", *argv[1:argv.index("--config")], "--config", str(config),
                             *argv[argv.index("--config") + 2:]], cwd=REPO, env=ENV, stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pids.append(proc.pid)
    _ready(sock)
    episode = send_command(sock, "start")["result"]
    time.sleep(0.3)
    proc.send_signal(getattr(signal, unit["Service"]["KillSignal"]))
    assert proc.wait(int(unit["Service"]["TimeoutStopSec"])) == 0
    [manifest] = (tmp_path / "d").glob(f"*/{episode}.json")
    assert read_manifest(manifest).status == "complete" and not list((tmp_path / "d").glob("*/*.partial"))
