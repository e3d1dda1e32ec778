"""`dexwild gui`: the collector's window, a client of the recorder process.

The recorder runs in a process of its own (`dexwild record` without --episodes): the one a systemd
user unit keeps running (docs/INSTALL.md), or, when none answers on the rig's control socket, one
this command starts, detached, with its output appended to <data_root>/recorder.log; that one ends
by itself once no window has polled it for a few seconds while no episode is recording. The window
attaches over the control socket (recorder/remote.py), so a window that crashes or is closed while
recording leaves the episode recording, and a new window attaches and shows the same state.
"""
from __future__ import annotations

import ctypes
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Callable, Mapping

from app.config import RigConfig, load_rig_config
from app.headless import rig_palm_rotations
from recorder.control import ControlError, send_command
from recorder.disk import DataRootError, check_data_root
from recorder.messages import CommandRefused
from recorder.remote import RemoteClient
from yamlconfig import ConfigError

LOG_NAME = "recorder.log"  # in the data root: what a recorder started by a window prints
SPAWN_WAIT_S = 30.0  # a recorder opens its socket in 1-3 s (imports); a slow mini-PC gets room
QUIT_WAIT_S = 15.0  # a recorder told to quit stops its devices and closes its files
_LOG_TAIL_LINES = 6


def gui_settings(rig: RigConfig):
    from ui.main_window import GuiSettings

    return GuiSettings(
        collectors=list(rig.session.collectors),
        locations=list(rig.session.locations),
        tasks=list(rig.session.tasks),
        trigger_keys=dict(rig.triggers.keys),
        debounce_s=rig.triggers.debounce_ms / 1000.0,
        palm_rotations=rig_palm_rotations(rig),
        session_file=rig.data_root / ".gui-session.json",
    )


def _show_problem(app, title: str, text: str) -> int:
    from ui.error_window import ProblemWindow

    window = ProblemWindow(title, text)
    window.show()
    app.exec()
    return 2


def config_problem_text(error: ConfigError) -> str:
    return (f"The rig configuration cannot be used: {error.problem} (file {error.file}, line {error.line}"
            f"{', setting ' + error.field if error.field else ''}). Ask whoever set up this computer to fix it; "
            "nothing was recorded.")


@dataclass
class SpawnedRecorder:
    proc: subprocess.Popen
    log: Path
    offset: int  # where this recorder's output begins in the log

    def output(self) -> list[str]:
        """What it has printed so far (its part of the log)."""
        try:
            with open(self.log, "rb") as f:
                f.seek(self.offset)
                return f.read().decode(errors="replace").splitlines()
        except OSError:
            return []


def recorder_command(config: Path, data_root: Path | None, replay: str | None, speed: float, loop: bool) -> list[str]:
    """The recorder process a window starts: `dexwild record` until quit, no stdin, ending by itself
    once no window polls it while idle."""
    cmd = [sys.executable, "-m", "app", "record", "--config", str(Path(config).absolute())]
    if data_root is not None:
        cmd += ["--data-root", str(Path(data_root).absolute())]
    if replay:
        cmd += ["--replay", str(Path(replay).absolute()), "--speed", repr(speed)] + (["--loop"] if loop else [])
    return cmd + ["--no-stdin", "--quit-when-unattached"]


def spawn_recorder(cmd: list[str], log: Path) -> SpawnedRecorder:
    """Start the recorder detached: its own session (a signal to the window's terminal or process
    group does not reach it), no stdin, output appended to `log` (unbuffered, so it is there when
    the window shows why the recorder ended)."""
    with open(log, "ab") as f:
        f.write(f"--- {datetime.now().isoformat(timespec='seconds')} started by dexwild gui (pid {os.getpid()}): "
                f"{' '.join(cmd)}\n".encode())
        f.flush()
        offset = f.tell()
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True, env=os.environ | {"PYTHONUNBUFFERED": "1"})
    return SpawnedRecorder(proc, log, offset)


def wait_for_recorder(client: RemoteClient, spawned: SpawnedRecorder, timeout_s: float = SPAWN_WAIT_S) -> str | None:
    """Attach to the recorder just started; None once attached, else why not (one line)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            client.connect()
            return None
        except (ControlError, CommandRefused, ValueError):
            pass
        if spawned.proc.poll() is not None:
            try:  # it ended: perhaps because another window's recorder got there first
                client.connect()
                return None
            except (ControlError, CommandRefused, ValueError):
                return _why_it_ended(spawned)
        if time.monotonic() > deadline:
            spawned.proc.terminate()
            return f"the recorder did not open its control socket {client.path} within {timeout_s:g} s (see {spawned.log})"
        time.sleep(0.1)


def _why_it_ended(spawned: SpawnedRecorder) -> str:
    lines = [line for line in spawned.output() if line.strip()]
    errors = [line.removeprefix("dexwild: error: ") for line in lines if line.startswith("dexwild: error: ")]
    if errors:
        return errors[-1]
    tail = " | ".join(lines[-_LOG_TAIL_LINES:]) or "it printed nothing"
    return f"the recorder ended at start (exit code {spawned.proc.returncode}): {tail} (see {spawned.log})"


def _problem_title(text: str) -> tuple[str, str]:
    if "is using" in text or "already running" in text:
        return "Already running", "Close it (or stop it) first, then start the window again."
    return "Cannot record here", "Ask whoever set up this computer to fix it."


def _program_of(pid: int) -> str:
    """What the process `pid` is, in collector words, from its command line."""
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return ""
    if "gui" in args:
        return "another DexWild window"
    if "record" in args:
        return ("the recorder of another DexWild window" if "--quit-when-unattached" in args
                else "a DexWild recorder started by hand or by the computer's service")
    if "episodes" in args:
        return "a DexWild episodes command (restore or recover)"
    return ""


def already_running_words(problem: str, rig: RigConfig) -> str:
    """A refusal because another program has this rig's data or control socket (lock.py,
    control.py name a pid and a path) in collector words: who it is and what to do."""
    if "is using" not in problem and "already running" not in problem:
        return problem
    m = re.search(r"pid (\d+)", problem)
    who = (_program_of(int(m.group(1))) if m else "") or (
        "a recovery of crashed episodes" if problem.startswith("a recovery") else "another DexWild recorder")
    since = re.search(r"session \S+-(\d{8})T(\d{2})(\d{2})(\d{2})Z", problem)
    started = f", started at {since.group(2)}:{since.group(3)} UTC" if since else ""
    return (f"{who[0].upper()}{who[1:]} is already recording on this computer for rig {rig.rig.id}{started}"
            + (f" (process {m.group(1)})" if m else "") + ". Only one can record at a time: use that window, or close it")


# The system libraries Qt's xcb (X11) platform plugin loads, with the Debian/Ubuntu package of each
# (from `ldd` on PySide6's libqxcb.so, Qt 6). Missing ones make QApplication abort with a long message.
XCB_LIBRARIES = {
    "libxcb-cursor.so.0": "libxcb-cursor0", "libxkbcommon-x11.so.0": "libxkbcommon-x11-0",
    "libxcb-icccm.so.4": "libxcb-icccm4", "libxcb-image.so.0": "libxcb-image0",
    "libxcb-keysyms.so.1": "libxcb-keysyms1", "libxcb-randr.so.0": "libxcb-randr0",
    "libxcb-render-util.so.0": "libxcb-render-util0", "libxcb-shape.so.0": "libxcb-shape0",
    "libxcb-xkb.so.1": "libxcb-xkb1", "libxcb-xfixes.so.0": "libxcb-xfixes0", "libxcb-sync.so.1": "libxcb-sync1",
    "libX11-xcb.so.1": "libx11-xcb1", "libEGL.so.1": "libegl1", "libGL.so.1": "libgl1",
    "libfontconfig.so.1": "libfontconfig1", "libdbus-1.so.3": "libdbus-1-3",
}


def qt_platform_problem(env: Mapping[str, str] = os.environ,
                        load: Callable[[str], object] = ctypes.CDLL) -> str | None:
    """Why Qt could not open a window here, in one line naming what to install; None when it can
    (as far as can be told without letting Qt abort the process). Only the X11 plugin is checked:
    offscreen, Wayland and others load what they need themselves."""
    platform = env.get("QT_QPA_PLATFORM", "") or ("wayland" if env.get("WAYLAND_DISPLAY") else "xcb")
    if platform.split(":")[0] != "xcb":
        return None
    if not env.get("DISPLAY"):
        return ("no screen to show the window on (DISPLAY is not set): run `dexwild gui` on the rig's own screen, "
                "or `dexwild record` to record without a window")
    missing = []
    for library, package in XCB_LIBRARIES.items():
        try:
            load(library)
        except OSError:
            missing.append(package)
    if missing:
        return (f"Qt cannot load its X11 platform plugin: install the system packages it needs with "
                f"`sudo apt install {' '.join(missing)}`, then start `dexwild gui` again")
    return None


def _start_recorder(rig: RigConfig, config: Path, data_root: Path | None, replay: str | None, speed: float,
                    loop: bool) -> tuple[SpawnedRecorder | None, str, str]:
    """Check what a recorder needs, then start one; (spawned, "", "") or (None, title, problem)."""
    if rig.simulation.pacing == "fast":
        return None, "Cannot record here", ("simulation.pacing: fast is for timed episodes (`dexwild record --episodes N`); "
                                            "the window records in real time: set simulation.pacing: realtime")
    if replay:
        from app.wiring import load_replay_for
        from devices.replay import ReplayError

        try:
            load_replay_for(rig, replay)
        except ReplayError as e:
            return None, "Cannot replay", str(e)
    try:
        check_data_root(rig.data_root, rig.create_data_root)  # what the recorder checks; the log goes there
        return spawn_recorder(recorder_command(config, data_root, replay, speed, loop), rig.data_root / LOG_NAME), "", ""
    except DataRootError as e:
        return None, "Cannot record here", str(e)
    except OSError as e:
        return None, "Cannot record here", f"cannot start the recorder: {e.strerror or e}"


def leave_recorder(sock: Path, spawned: SpawnedRecorder | None, config: Path) -> None:
    """The window closed: an episode recording goes on (said on stderr); an idle recorder this
    window started is told to quit."""
    try:
        st = send_command(sock, "status", 5.0, retry_s=1.0)["status"]
    except (ControlError, KeyError, TypeError):
        return  # gone already
    if st.get("state") == "recording":
        print(f"dexwild: the recorder goes on recording {st.get('episode_id')}: stop it with the pedal or "
              f"`dexwild ctl stop --config {config}`" + ("; it quits by itself afterwards" if spawned else ""),
              file=sys.stderr)
        return
    if spawned is None or spawned.proc.poll() is not None:
        return  # not ours (a service's), or ended already
    try:
        send_command(sock, "quit", 5.0, retry_s=1.0)
        spawned.proc.wait(QUIT_WAIT_S)
    except (ControlError, subprocess.TimeoutExpired) as e:
        print(f"dexwild: the recorder (pid {spawned.proc.pid}) did not quit ({e}); see {spawned.log}", file=sys.stderr)


def run_gui(config: Path, data_root: Path | None = None, replay: str | None = None, speed: float = 1.0,
            loop: bool = False) -> int:
    """The window on the rig's recorder, started first if none runs; `replay`: the recorder started
    plays an episode file as the live devices (devices/replay.py)."""
    from PySide6.QtCore import QTimer
    from PySide6.QtWidgets import QApplication

    from ui.main_window import MainWindow

    if QApplication.instance() is None and (qt_problem := qt_platform_problem()):
        print(f"dexwild: error: {qt_problem}", file=sys.stderr)  # before Qt, which would abort
        return 2
    app = QApplication.instance() or QApplication(sys.argv[:1])
    try:
        rig = load_rig_config(config, data_root)
    except ConfigError as e:
        print(f"dexwild: error: {e}", file=sys.stderr)
        return _show_problem(app, "Configuration problem", config_problem_text(e))
    sock = rig.recorder.control_socket
    client = RemoteClient(sock, rig.data_root / LOG_NAME)
    spawned = None
    try:
        client.connect()  # a recorder runs already (the service's, or one a crashed window left)
        if replay:
            print(f"dexwild: a recorder is already running on {sock}: showing it, not the replay", file=sys.stderr)
    except (ControlError, CommandRefused, ValueError):
        spawned, title, problem = _start_recorder(rig, config, data_root, replay, speed, loop)
        if spawned is not None:
            problem = wait_for_recorder(client, spawned) or ""
            title, advice = _problem_title(problem)
        else:
            advice = "Ask whoever set up this computer to fix it."
        if problem:
            print(f"dexwild: error: {problem}", file=sys.stderr)
            shown = already_running_words(problem, rig)  # stderr keeps the pid and path, for whoever reads logs
            return _show_problem(app, title, f"{shown}. {advice} Nothing was recorded or changed.")
    window = MainWindow(client, gui_settings(rig), session_from_recorder=spawned is None)
    window.quit_requested.connect(app.quit)
    watch = QTimer(window)
    if spawned is not None:
        def ended() -> None:  # a recorder told to quit (`ctl quit`) takes its window along
            if spawned.proc.poll() == 0:
                watch.stop()
                window.close_now()

        watch.timeout.connect(ended)
        watch.start(250)
    signal.signal(signal.SIGINT, lambda *_: app.quit())
    signal.signal(signal.SIGTERM, lambda *_: app.quit())
    window.show()
    try:
        return app.exec()
    finally:
        watch.stop()
        window.close_now()  # the program ends (closed after its question, or a signal): no more asking
        client.close()
        leave_recorder(sock, spawned, config)
