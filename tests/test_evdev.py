"""Pedal / clicker keys read straight from an evdev node (the records and the decoder alone:
tests/test_evdev_records.py): a FIFO standing in for /dev/input/eventN (unplug and replug included), a
real TriggerMap, the headless recorder end to end, and a real uinput keyboard where the kernel has one."""
from __future__ import annotations

import errno
import fcntl
import os
import shutil
import struct
import threading
import time
from pathlib import Path

import pytest

from devices.evdev_trigger import (
    EVENT,
    EVIOCGRAB,
    EvdevTrigger,
    parse_proc_devices,
)
from recorder.triggers import TriggerMap
from tests.evdev_helpers import EV_KEY, KEY_B, KEY_PAGEDOWN, KEY_PAGEUP, PROC, held, tap
from tests.helpers import CONFIGS, spawn, wait_for_line


def wait_for(cond, what: str, timeout: float = 10.0) -> None:
    """Poll a condition (a failure bound, not a timing assertion)."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


# ---- the reader on a FIFO standing in for /dev/input/eventN ------------------------------------
class FakePedal:
    """A FIFO at a /dev/input-like path; `plug()` opens its writer once the reader has it open."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fd: int | None = None

    def plug(self) -> None:
        if not self.path.exists():
            os.mkfifo(self.path)

        def opened() -> bool:
            try:
                self.fd = os.open(self.path, os.O_WRONLY | os.O_NONBLOCK)
                return True
            except OSError as e:  # ENXIO: nobody reads it yet
                assert e.errno == errno.ENXIO
                return False

        wait_for(opened, "the reader to open the FIFO")

    def send(self, data: bytes) -> None:
        assert os.write(self.fd, data) == len(data)

    def unplug(self) -> None:
        self.path.unlink()  # the by-id link goes first, then the reader sees the node die
        os.close(self.fd)
        self.fd = None


class Clock:
    """The recorder clock the trigger map debounces on; only the test moves it."""

    def __init__(self) -> None:
        self.ns = 10**12

    def __call__(self) -> int:
        return self.ns


@pytest.fixture
def rig(tmp_path: Path):
    """A pedal with two key nodes (FIFOs event7, event8), a reader started on it by name, and a real
    TriggerMap behind it."""
    pedal, consumer = FakePedal(tmp_path / "event7"), FakePedal(tmp_path / "event8")
    (tmp_path / "devices").write_text(PROC.replace("Logitech USB Receiver", "Test Pedal"))
    clock, actions, lines = Clock(), [], []
    triggers = TriggerMap({"page_down": "toggle", "page_up": "delete_last"}, 0.3, actions.append, clock)
    reader = EvdevTrigger("Test Pedal", triggers.press, keys=["page_down", "page_up"], retry_s=0.01,
                          report=lines.append, proc_devices=tmp_path / "devices", dev_dir=tmp_path)
    os.mkfifo(pedal.path)
    os.mkfifo(consumer.path)
    reader.start()
    pedal.plug()
    consumer.plug()
    wait_for(lambda: reader.status().connected, "the reader to open both nodes")
    yield pedal, consumer, reader, clock, actions, lines
    reader.stop()
    for p in (pedal, consumer):
        if p.fd is not None:
            os.close(p.fd)


def test_presses_reach_the_trigger_map_debounced_and_a_held_key_toggles_once(rig) -> None:
    pedal, consumer, reader, clock, actions, lines = rig
    assert lines == [f"pedal Test Pedal: reading {pedal.path}, {consumer.path}, grabbed"]
    pedal.send(held(KEY_PAGEDOWN, 8))
    clock.ns += 10**9  # far past the debounce: were an autorepeat a press, it would toggle again
    consumer.send(tap(KEY_PAGEUP))  # the device's other key node
    wait_for(lambda: "delete_last" in actions, "the page_up press")
    assert actions == ["toggle", "delete_last"]
    # A bounce: two presses within the debounce time are one toggle.
    clock.ns += 10**9
    pedal.send(tap(KEY_PAGEDOWN) + tap(KEY_PAGEDOWN))
    clock.ns += 10**9
    pedal.send(tap(KEY_PAGEUP))
    wait_for(lambda: actions.count("delete_last") == 2, "the second page_up")
    assert actions == ["toggle", "delete_last", "toggle", "delete_last"]
    st = reader.status()
    assert st.connected and st.presses == 5 and st.repeats == 8 and st.last_error is None


def test_a_record_split_across_two_writes_is_delivered_whole(rig) -> None:
    pedal, _, reader, clock, actions, _ = rig
    data = tap(KEY_PAGEUP) + tap(KEY_PAGEDOWN)
    cut = len(tap(KEY_PAGEUP)) + EVENT.size + 10  # after the page_up tap, inside the page_down press
    pedal.send(data[:cut])
    wait_for(lambda: actions == ["delete_last"], "the first part")  # read, with 10 bytes left over
    pedal.send(data[cut:])
    wait_for(lambda: len(actions) == 2, "the completed record")
    assert actions == ["delete_last", "toggle"] and reader.status().bad == 0


def test_an_unplugged_pedal_is_reported_once_and_read_again_when_it_returns(rig) -> None:
    pedal, consumer, reader, clock, actions, lines = rig
    pedal.send(tap(KEY_PAGEDOWN))
    wait_for(lambda: actions == ["toggle"], "the first press")
    pedal.unplug()
    wait_for(lambda: not reader.status().connected, "the reader to notice")
    tries = reader.status().attempts
    wait_for(lambda: reader.status().attempts >= tries + 5, "five more tries while it is away")
    assert lines[1:] == [f"pedal Test Pedal: {pedal.path} gone (end of file); waiting for it to return"]
    assert reader.status().losses == 1 and "not found" in reader.status().last_error
    pedal.plug()
    wait_for(lambda: reader.status().connected, "the reader to reopen it")
    clock.ns += 10**9
    pedal.send(tap(KEY_PAGEDOWN))
    wait_for(lambda: len(actions) == 2, "a press after the replug")
    assert lines[2:] == [f"pedal Test Pedal: back: reading {pedal.path}, {consumer.path}, grabbed"]
    thread = reader._thread
    reader.stop()
    assert thread is not None and not thread.is_alive()


def test_a_problem_that_persists_is_one_line_and_a_failing_action_does_not_end_the_reader(tmp_path: Path) -> None:
    lines: list[str] = []
    plain = tmp_path / "not-a-device"
    plain.write_text("x")
    reader = EvdevTrigger(str(plain), lambda name: None, retry_s=0.01, report=lines.append)
    reader.start()
    try:
        wait_for(lambda: reader.status().attempts >= 5, "five tries")
    finally:
        reader.stop()
    assert lines == [f"pedal {plain}: {plain} is not an input event device"]

    got: list[str] = []

    def on_key(name: str) -> None:
        got.append(name)
        if len(got) == 1:
            raise RuntimeError("the recorder refused")

    pedal = FakePedal(tmp_path / "event3")
    reader = EvdevTrigger(str(pedal.path), on_key, retry_s=0.01, report=lines.append)
    os.mkfifo(pedal.path)
    reader.start()
    try:
        pedal.plug()
        pedal.send(tap(KEY_PAGEDOWN) + tap(KEY_B))
        wait_for(lambda: got == ["page_down", "b"], "both keys")
        assert reader.status().connected
    finally:
        reader.stop()
        os.close(pedal.fd)


def test_headless_recording_is_driven_by_the_pedal(tmp_path: Path) -> None:
    pedal = FakePedal(tmp_path / "pedal-event-kbd")
    os.mkfifo(pedal.path)
    config = tmp_path / "rig.yaml"
    shutil.copy(CONFIGS / "sim-single.yaml", config)
    with config.open("a") as f:
        f.write(f"\ntriggers:\n  input_device: {pedal.path}\n")
    proc = spawn("record", "--config", str(config), "--data-root", str(tmp_path / "d"), "--no-stdin")
    try:
        wait_for_line(proc, "ready:")
        pedal.plug()
        pedal.send(tap(KEY_PAGEDOWN))
        episode = wait_for_line(proc, "toggle: started ").split()[-1]
        pedal.send(tap(16))  # KEY_Q: quit
        assert episode in wait_for_line(proc, "stopped ")
        assert proc.wait(20) == 0
    finally:
        proc.kill()
        if pedal.fd is not None:
            os.close(pedal.fd)


# ---- a real virtual keyboard, where the kernel has uinput --------------------------------------
def _iow(kind: str, nr: int, size: int) -> int:
    return (1 << 30) | (size << 16) | (ord(kind) << 8) | nr


UI_SET_EVBIT, UI_SET_KEYBIT = _iow("U", 100, 4), _iow("U", 101, 4)
UI_DEV_SETUP = _iow("U", 3, 92)  # struct uinput_setup: input_id (4 x u16), char name[80], u32
UI_DEV_CREATE, UI_DEV_DESTROY = (ord("U") << 8) | 1, (ord("U") << 8) | 2


def _uinput_or_skip() -> int:
    try:
        return os.open("/dev/uinput", os.O_WRONLY | os.O_NONBLOCK)
    except OSError as e:
        pytest.skip(f"no usable /dev/uinput here ({e.strerror}): the kernel has no uinput or the container hides it")


class VirtualKeyboard:
    def __init__(self, name: str) -> None:
        self.name = name
        self.fd: int | None = None

    def create(self) -> None:
        self.fd = _uinput_or_skip()
        fcntl.ioctl(self.fd, UI_SET_EVBIT, EV_KEY)
        for code in (KEY_PAGEUP, KEY_PAGEDOWN, KEY_B):
            fcntl.ioctl(self.fd, UI_SET_KEYBIT, code)
        setup = struct.pack("<4H80sI", 0x03, 0x1234, 0x5678, 1, self.name.encode(), 0)
        fcntl.ioctl(self.fd, UI_DEV_SETUP, setup)
        fcntl.ioctl(self.fd, UI_DEV_CREATE)

    def send(self, data: bytes) -> None:
        os.write(self.fd, data)

    def destroy(self) -> None:
        if self.fd is not None:
            fcntl.ioctl(self.fd, UI_DEV_DESTROY)
            os.close(self.fd)
            self.fd = None


def test_a_real_uinput_keyboard_found_by_name_grabbed_unplugged_and_replugged() -> None:
    name = f"dexwild test pedal {os.getpid()}"
    kbd = VirtualKeyboard(name)
    kbd.create()
    actions: list[str] = []
    lines: list[str] = []
    clock = Clock()
    triggers = TriggerMap({"page_down": "toggle", "b": "delete_last"}, 0.3, actions.append, clock)
    reader = EvdevTrigger(name, triggers.press, retry_s=0.05, report=lines.append)
    try:
        listed = lambda: [d for d in parse_proc_devices(Path("/proc/bus/input/devices").read_text()) if d.name == name]  # noqa: E731
        wait_for(listed, "the kernel to list the virtual keyboard")
        node = Path("/dev/input") / listed()[0].event_node
        try:
            wait_for(node.exists, f"{node} (devtmpfs or udev makes it)", timeout=5.0)
        except AssertionError:
            pytest.skip(f"the kernel made the device but {node} does not appear (no devtmpfs in this container)")
        reader.start()
        wait_for(lambda: reader.status().connected, "the reader to open it")
        assert reader.status().nodes == (str(node),) and f"({name}), grabbed" in lines[0]
        other = os.open(node, os.O_RDONLY)
        try:  # the grab is real: a second grab (another reader, the desktop) is refused
            with pytest.raises(OSError) as info:
                fcntl.ioctl(other, EVIOCGRAB, 1)
            assert info.value.errno == errno.EBUSY
        finally:
            os.close(other)
        kbd.send(held(KEY_PAGEDOWN, 4))
        clock.ns += 10**9
        kbd.send(tap(KEY_B))
        wait_for(lambda: "delete_last" in actions, "the keys")
        assert actions == ["toggle", "delete_last"] and reader.status().repeats == 4
        kbd.destroy()  # unplugged
        wait_for(lambda: reader.status().losses == 1, "the reader to notice the unplug")
        kbd.create()  # plugged in again: a new eventN, found again by name
        wait_for(lambda: reader.status().connected, "the reader to reopen it")
        clock.ns += 10**9
        kbd.send(tap(KEY_PAGEDOWN))
        wait_for(lambda: len(actions) == 3, "a press after the replug")
        assert sum("gone" in line for line in lines) == 1 and lines[-1].startswith(f"pedal {name}: back: reading ")
    finally:
        reader.stop()
        kbd.destroy()


def test_the_reader_thread_ends_on_stop_even_while_the_device_is_missing(tmp_path: Path) -> None:
    reader = EvdevTrigger(str(tmp_path / "absent"), lambda n: None, retry_s=30.0, report=lambda line: None)
    reader.start()
    wait_for(lambda: reader.status().attempts == 1, "the first try")
    thread = reader._thread
    stopped = threading.Event()
    threading.Thread(target=lambda: (reader.stop(), stopped.set()), daemon=True).start()
    assert stopped.wait(10) and not thread.is_alive()
