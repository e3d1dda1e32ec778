"""Headless recording: a fixed number of timed episodes, or commands from stdin keys, the control
socket and (optionally) the keyboard and the pedal, until quit.

Run until quit, this is also the recorder process behind the collector's window (`dexwild gui`
attaches to it over the control socket, or starts it): the triggers live here, so the pedal works
with no window, and a window that crashes leaves the episode recording. With an `upload:` section
in the rig config the uploader runs here too (app/recorder_upload.py), and the window shows it.
"""
from __future__ import annotations

import os
import selectors
import signal
import sys
import termios
import threading
import time
import tty
from pathlib import Path
from typing import Callable, TextIO

from app.config import RigConfig
from contract import topics
from devices.config import PalmCameraConfig
from contract.manifest import Manifest
from app.wiring import build_recorder, load_replay_for, replay_recorder, replay_rig, simulate_rig
from recorder.control import ControlServer, perform
from recorder.messages import CommandRefused
from recorder.recorder import Recorder
from recorder.timed import wait_until_ready
from recorder.trigger_dispatch import TriggerDispatch
from recorder.triggers import TriggerMap
from recorder.window_commands import WindowLink

class UsageError(Exception):
    """The command line asks for something this configuration cannot do."""


_CHAR_KEYS = {" ": "space", "\n": "enter", "\r": "enter", "\t": "tab", "\x1b": "esc"}
UNATTACHED_GRACE_S = 5.0  # --quit-when-unattached: idle this long with no window polling, the process ends
_IDLE_CHECK_S = 0.25


class StdinKeys:
    """Reads key presses from stdin (single characters; a terminal is put in cbreak mode)."""

    def __init__(self, on_key: Callable[[str], None], stream: TextIO = sys.stdin) -> None:
        self._on_key = on_key
        self._fd = stream.fileno()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="stdin-keys", daemon=True)
        self._saved = None

    def start(self) -> None:
        if os.isatty(self._fd):
            self._saved = termios.tcgetattr(self._fd)
            tty.setcbreak(self._fd)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        if self._saved is not None:
            termios.tcsetattr(self._fd, termios.TCSADRAIN, self._saved)

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._fd, selectors.EVENT_READ)
        while not self._stop.is_set():
            if not sel.select(timeout=0.1):
                continue
            data = os.read(self._fd, 64)
            if not data:  # EOF: nothing more will come from stdin
                return
            for ch in data.decode(errors="replace"):
                self._on_key(_CHAR_KEYS.get(ch, ch))


def where_output_goes() -> str:
    """Where this process's output can be read, for a window to name when the recorder stops: the
    journal of the systemd unit running it, or the file its stdout goes to ("" for a terminal)."""
    if os.environ.get("INVOCATION_ID"):  # set by systemd for the processes of a unit
        try:
            cgroup = Path("/proc/self/cgroup").read_text()
        except OSError:
            cgroup = ""
        unit = next((c.strip() for c in reversed(cgroup.split("/")) if c.strip().endswith(".service")), "")
        if unit:
            return f"`journalctl {'--user ' if '/user@' in cgroup else ''}-u {unit}`"
    try:
        target = os.readlink("/proc/self/fd/1")
    except OSError:
        return ""
    return target if target.startswith("/") and not target.startswith("/dev/") else ""


def rig_palm_rotations(rig: RigConfig) -> dict[str, int]:
    """Palm image topic -> mounting rotation, for the window's previews."""
    return {topics.palm_image(d.side, d.role): d.rotation for d in rig.devices if isinstance(d, PalmCameraConfig)}


def run_headless(
    rig: RigConfig,
    episodes: int | None = None,
    duration_s: float = 5.0,
    read_stdin: bool = True,
    out: Callable[[str], None] = print,
    recorder: Recorder | None = None,
    quit_when_unattached_s: float | None = None,
    palm_rotations: dict[str, int] | None = None,
) -> int:
    """Record; returns the process exit code (0 ok, 1 a command was refused in timed mode).
    `recorder`: one already built (a replay's) instead of the rig's devices.
    `quit_when_unattached_s`: (run until quit only) end once no window has polled for this long
    and no episode is recording: the recorder a window started does not outlive it for ever, yet
    an episode a crashed window leaves goes on until the pedal (or `ctl stop`) stops it.
    `palm_rotations`: what the window's previews are told (default: the rig's palm cameras)."""
    if quit_when_unattached_s is not None and episodes:
        raise UsageError("--quit-when-unattached goes with a recorder that runs until quit, not with --episodes")
    if recorder is None and rig.simulation.pacing == "fast":
        return run_fast_simulation(rig, episodes, duration_s, out)
    recorder = recorder or build_recorder(rig)
    quit_event = threading.Event()
    dispatch = TriggerDispatch(lambda action: perform(recorder, action), quit_event.set, out)
    triggers = TriggerMap(rig.triggers.keys, rig.triggers.debounce_ms / 1000.0, dispatch.dispatch, recorder.clock.mono_ns)
    recorder.claim()  # data root usable and ours, before anything starts
    uploads = None
    if rig.upload is not None:
        from app.recorder_upload import RecorderUploader  # only rigs that upload import the uploader

        uploads = RecorderUploader(recorder.settings.data_root, rig.upload, recorder.status, out)
    window = WindowLink(on_key=triggers.press, on_poll=dispatch.window_polled,
                        palm_rotations=rig_palm_rotations(rig) if palm_rotations is None else palm_rotations,
                        trigger_keys=dict(rig.triggers.keys), output=where_output_goes(),
                        upload=uploads.view if uploads else None, on_upload_retry=uploads.retry_now if uploads else None)
    server = ControlServer(rig.recorder.control_socket, recorder, quit_event.set, window=window)
    try:
        server.start()  # before any device starts: a clash on the socket path fails here, in one line
        recovered = recorder.open()
    except BaseException:
        server.stop()
        recorder.close()
        raise
    for r in recovered:
        out(f"recovered {r.partial.name}: {r.reason}")
    for problem in recorder.store.problems:
        out(f"skipped {problem}")
    out(recorder.disk_state)
    extras: list = []
    code = 0
    try:
        if uploads is not None:
            uploads.start()  # after open: the data root exists and the recorder holds it
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: quit_event.set())
        if read_stdin and sys.stdin is not None and not sys.stdin.closed:
            extras.append(StdinKeys(triggers.press))
        if rig.triggers.keyboard:
            from devices.keyboard import KeyboardTrigger

            extras.append(KeyboardTrigger(triggers.press))
        if rig.triggers.input_device:
            from devices.evdev_trigger import EvdevTrigger

            # Grabbed (EVIOCGRAB): pedal presses do not also type into whatever has focus.
            extras.append(EvdevTrigger(rig.triggers.input_device, triggers.press, keys=rig.triggers.keys, report=out))
        for e in extras:
            e.start()
        if not wait_until_ready(recorder, 10.0):
            bad = [f"{d.name} ({d.state}{': ' + d.last_error if d.last_error else ''})" for d in recorder.status().devices if d.state != "ok"]
            out("warning: not every device is delivering: " + ", ".join(bad))
        out(f"ready: session {recorder.session}, control socket {rig.recorder.control_socket}")
        if episodes:
            for _ in range(episodes):
                if quit_event.is_set():
                    break
                try:
                    episode_id = recorder.start()
                except CommandRefused as e:
                    out(f"start refused: {e}")
                    code = 1
                    break
                out(f"recording {episode_id}")
                quit_event.wait(duration_s)
                st = recorder.status()
                if st.state == "recording" and st.episode_id == episode_id:
                    s = recorder.stop()
                    out(f"stopped {s.episode_id}: {s.duration_s:.2f} s, {s.drops} drops")
                    continue
                last = st.last_episode
                if last is not None and last.episode_id == episode_id:
                    why = (f"({last.stop_reason})" if last.stop_reason
                           else "by a command from outside this run (control socket or a trigger)")
                    out(f"stopped {last.episode_id} {why}: {last.duration_s:.2f} s, {last.drops} drops")
                    if not last.stop_reason:
                        continue
                else:
                    out(f"recording ended: {st.message or 'the episode was stopped from outside this run'}")
                code = 1
                break
        elif quit_when_unattached_s is None:
            quit_event.wait()
        else:
            while not quit_event.wait(_IDLE_CHECK_S):
                if dispatch.unattached_for() >= quit_when_unattached_s and recorder.status().state != "recording":
                    out(f"no window attached for {quit_when_unattached_s:g} s and not recording: quitting")
                    break
    finally:
        for e in extras:
            e.stop()
        if recorder.status().state == "recording":
            s = recorder.stop()
            out(f"stopped {s.episode_id}: {s.duration_s:.2f} s, {s.drops} drops")
        if uploads is not None:
            uploads.stop()  # the request under way ends; the next start resumes it
        server.stop()
        recorder.close()
    return code


def run_fast_simulation(rig: RigConfig, episodes: int | None, duration_s: float, out: Callable[[str], None]) -> int:
    """`simulation.pacing: fast`: timed episodes rendered as fast as possible, no live devices."""
    if not episodes:
        raise UsageError("simulation.pacing: fast records timed episodes only: give --episodes N")
    if not all(d.simulated for d in rig.devices):
        raise UsageError("simulation.pacing: fast needs every device simulated")
    return _run_virtual(lambda: simulate_rig(rig, episodes, duration_s), "simulation", "simulated",
                        episodes, duration_s, out)


def _run_virtual(record: Callable[[], list[Manifest]], what: str, done: str, episodes: int, duration_s: float,
                 out: Callable[[str], None]) -> int:
    """Timed episodes on a virtual clock (fast simulation, `--speed max` replay): one line per
    episode, then how long it took; 1 if recording stopped early."""
    t0 = time.monotonic()
    try:
        manifests = record()
    except CommandRefused as e:
        out(f"{what} stopped: {e}")
        return 1
    for m in manifests:
        out(f"stopped {m.episode_id}: {m.duration_s:.2f} s, {m.drops} drops")
    out(f"{done} {episodes} x {duration_s:g} s in {time.monotonic() - t0:.1f} s")
    return 0


def run_replay(rig: RigConfig, path: str, speed: float | None, episodes: int | None, duration_s: float,
               read_stdin: bool = True, loop: bool = False, out: Callable[[str], None] = print,
               quit_when_unattached_s: float | None = None) -> int:
    """`dexwild record --replay FILE`: the episode's devices instead of the rig's, at `speed` times
    the recorded pace, or (speed None: `--speed max`) timed episodes on a virtual clock."""
    replay = load_replay_for(rig, path)
    for problem in replay.skipped:
        out(f"replay: skipped {problem}")
    if speed is not None:
        return run_headless(rig, episodes, duration_s, read_stdin, out,
                            recorder=replay_recorder(rig, replay, speed, loop),
                            quit_when_unattached_s=quit_when_unattached_s, palm_rotations=replay.palm_rotations())
    if not episodes:
        raise UsageError("--speed max records timed episodes only: give --episodes N")
    return _run_virtual(lambda: replay_rig(rig, replay, episodes, duration_s, loop), "replay",
                        f"replayed {replay.meta.episode_id}:", episodes, duration_s, out)
