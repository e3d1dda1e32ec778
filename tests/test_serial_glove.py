"""The serial glove adapter on a real pseudo-terminal through real pyserial (garbage, split frames, bad
CRCs, a port that vanishes and comes back), ending in an episode file recorded by the real Recorder.
The framing, payload and clock mapping alone are tests/test_serial_glove_wire.py."""
from __future__ import annotations

import dataclasses
import os
import select
import threading
import time
import tty
from typing import Callable

import numpy as np
import pytest

from app.config import load_rig_config
from app.wiring import build_recorder
from contract import topics
from contract.reader import EpisodeReader
from devices.base import DeviceError
from devices.clock import Clock
from devices.config import GloveConfig, PalmCameraConfig, TrackingCameraConfig
from devices.registry import DRIVERS, DeviceContext
from devices.runner import DeviceRunner
from devices.serial_glove import (
    TYPE_SKELETON,
    SerialGlove,
    encode_skeleton_payload,
)
from devices.serial_link import (
    HEADER_SIZE,
    encode_frame,
)
from tests.conftest import CONFIGS
from tests.serial_glove_helpers import glove_frame, marker_of, skeleton

TOPIC = topics.glove_skeleton("right")


def wait_for(cond: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    """Poll a condition (a deadline, not a timed assertion: the test fails only if it never holds)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


# ---- the adapter on a pseudo-terminal ----------------------------------------------------------
class Pty:
    """A pseudo-terminal pair: the test writes the glove's bytes into the master end, the adapter
    opens the slave path with pyserial. Writing runs in a thread: the pty holds only ~17 kB."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo or line editing before pyserial opens it
        self.path = os.ttyname(self.slave)

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            select.select([], [self.master], [], 1.0)
            view = view[os.write(self.master, view):]

    def write_soon(self, data: bytes) -> threading.Thread:
        t = threading.Thread(target=self.write, args=(data,), daemon=True)
        t.start()
        return t

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


@pytest.fixture
def pty_pair():
    p = Pty()
    yield p
    p.close()


def _glove(port: str, side: str = "right", **kw) -> SerialGlove:
    return SerialGlove(GloveConfig(name=f"{side}_glove", side=side, driver="serial", port=port), Clock(), **kw)


def read_until(dev: SerialGlove, n: int, timeout_s: float = 10.0) -> list:
    got: list = []
    assert wait_for(lambda: len(got) >= n or bool(got.extend(dev.read())), timeout_s), f"{len(got)} of {n}"
    return got


def test_good_frames_garbage_bad_crcs_and_nan_through_pyserial(pty_pair):
    dev = _glove(pty_pair.path)
    dev.open()
    try:
        assert dev.describe() == {}
        base = 5_000_000
        frames = [glove_frame(k, base + 8333 * k) for k in range(20)]
        bad = bytearray(frames[5])
        bad[100] ^= 0xFF
        nan_pos = skeleton("right", 6)[0]
        nan_pos[2, 1] = np.nan
        nan = encode_frame(TYPE_SKELETON, 6, base + 8333 * 6, encode_skeleton_payload("right", nan_pos, skeleton()[1]))
        stream = b"\x00garbage\xa5" + b"".join(frames[:5]) + bytes(bad) + nan + b"\xa5\x5a\x01\x01" + b"".join(frames[7:])
        writer = pty_pair.write_soon(stream)
        got = read_until(dev, 18)
        writer.join()
        assert [marker_of(r.payload.positions) for r in got] == [k for k in range(20) if k not in (5, 6)]
        assert all(r.topic == TOPIC and r.payload.frame_id == "right_wrist" for r in got)
        np.testing.assert_array_equal(got[0].payload.orientations, skeleton()[1].astype(np.float32))
        s = dev.mapper.settle_frames
        assert [r.capture_mono_ns is None for r in got] == [True] * (s - 1) + [False] * (18 - s + 1)
        assert dev.describe() == {"timestamps": "device"}
        assert dev.decoder.stats.bad_crc >= 1 and dev.bad_payload == 1
        assert "node 2 position is not finite" in dev.last_problem
        assert dev.lost_frames == 2  # seq 5 and 6 never arrived intact
        # Split across reads: half a frame, a read that returns empty-handed, then the rest.
        last = glove_frame(20, base + 8333 * 20)
        pty_pair.write(last[:300])
        assert wait_for(lambda: dev.read() == [] and dev.decoder.pending == 300)
        pty_pair.write(last[300:])
        assert [marker_of(r.payload.positions) for r in read_until(dev, 1)] == [20]
    finally:
        dev.close()


def test_the_port_closing_mid_stream_is_a_device_error_with_the_reason(pty_pair):
    dev = _glove(pty_pair.path)
    dev.open()
    pty_pair.write(glove_frame(0, 1000))
    assert len(read_until(dev, 1)) == 1
    os.close(pty_pair.master)  # the cable is pulled: pyserial's read fails (EIO / "no data")
    with pytest.raises(DeviceError, match=r"^right_glove: serial port /dev/pts/\d+ failed \(unplugged\?\): ") as e:
        read_until(dev, 1)
    assert "\n" not in str(e.value)
    dev.close()
    dev.close()  # safe twice


def test_the_wrong_hand_silence_and_noise_each_say_what_is_wrong(pty_pair):
    dev = _glove(pty_pair.path)
    dev.open()
    pty_pair.write(glove_frame(0, 1000, side="left"))
    with pytest.raises(DeviceError, match="is a left glove, this device is the right one"):
        read_until(dev, 1)
    dev.close()
    quick = _glove(pty_pair.path, silence_s=0.3)
    quick.open()
    with pytest.raises(DeviceError, match=r"no data on /dev/pts/\d+ for 0\.\d s"):
        read_until(quick, 1)
    quick.close()
    quick.open()
    noisy = bytearray(b"".join(glove_frame(k, k) for k in range(3)))
    for i in range(HEADER_SIZE + 10, len(noisy), 724):
        noisy[i] ^= 0x40  # as a wrong baudrate or a noisy line would
    pty_pair.write(bytes(noisy))
    with pytest.raises(DeviceError, match=r"2172 bytes .* no usable frame \(3 bad CRC\): wrong baudrate"):
        read_until(quick, 1)
    quick.close()


def test_open_says_why_it_cannot(pty_pair, tmp_path):
    with pytest.raises(DeviceError, match="no port configured"):
        SerialGlove(GloveConfig(name="g", side="right", driver="serial"), Clock()).open()
    with pytest.raises(DeviceError, match=f"cannot open serial port {tmp_path}/nope"):
        _glove(str(tmp_path / "nope")).open()
    with pytest.raises(DeviceError, match="cannot open serial port bogus://x"):
        _glove("bogus://x").open()
    first = _glove(pty_pair.path)
    first.open()
    try:  # two readers would each get half the bytes: the second is refused
        with pytest.raises(DeviceError, match="exclusively lock"):
            _glove(pty_pair.path).open()
    finally:
        first.close()


def test_the_registry_makes_it_for_driver_serial_and_the_runner_reconnects_to_a_new_port(tmp_path):
    link = tmp_path / "usb-Glove_right-if00"  # as /dev/serial/by-id/ would name it
    cfg = GloveConfig(name="right_glove", side="right", driver="serial", port=str(link), fps=200)
    dev = DRIVERS.make(cfg, DeviceContext(clock=Clock(), sides=("right",)))
    assert isinstance(dev, SerialGlove)
    got: list[int] = []
    ptys = [Pty()]
    os.symlink(ptys[0].path, link)
    stop = threading.Event()
    gen = [1]

    def glove() -> None:  # streams at ~200 Hz into whichever pty is plugged in now
        k = 0
        while not stop.wait(0.005):
            try:
                os.write(ptys[-1].master, glove_frame(k + 1000 * gen[0], 1_000_000 + 5000 * k))
            except OSError:  # full (nobody reading) or just unplugged: the frame is lost, as on a wire
                pass
            k += 1

    writer = threading.Thread(target=glove, daemon=True)
    for p in ptys:
        os.set_blocking(p.master, False)
    runner = DeviceRunner(dev, lambda d, r, now: got.append(marker_of(r.payload.positions) // 1000), Clock(), 0.05)
    runner.start()
    writer.start()
    try:
        assert wait_for(lambda: got.count(1) >= 10)
        ptys.append(Pty())  # the glove comes back on another port; udev re-points the by-id link
        os.set_blocking(ptys[1].master, False)
        os.symlink(ptys[1].path, tmp_path / "tmp-link")
        os.replace(tmp_path / "tmp-link", link)
        gen[0] = 2
        ptys[0].close()  # ... after the old one vanished
        assert wait_for(lambda: got.count(2) >= 10)
        health = runner.health()
        assert health.connected and health.errors >= 1
        assert "serial port" in health.last_error and "failed (unplugged?)" in health.last_error
    finally:
        stop.set()
        runner.stop()
        writer.join(2)
        for p in ptys:
            p.close()


# ---- end to end: the real recorder, a live clock, the glove on a pty --------------------------------
def test_an_episode_holds_the_glove_at_its_own_capture_times(tmp_path, pty_pair):
    rig = load_rig_config(CONFIGS / "sim-single.yaml", tmp_path / "data")
    devices = []
    for c in rig.devices:
        if isinstance(c, GloveConfig):
            devices.append(dataclasses.replace(c, simulated=False, driver="serial", port=pty_pair.path))
        elif isinstance(c, TrackingCameraConfig):  # kept small: a live clock renders in real time
            devices.append(dataclasses.replace(c, resolution=(320, 240), fps=30))
        elif not isinstance(c, PalmCameraConfig):
            devices.append(c)
    rig.devices = devices
    t0 = time.monotonic_ns() - 3_000_000_000  # the glove booted 3 s ago: its clock reads ~3 s
    sent: dict[int, int] = {}
    stop = threading.Event()
    os.set_blocking(pty_pair.master, False)

    def glove() -> None:
        k = 0
        while not stop.wait(1 / 120):
            now = time.monotonic_ns()
            dev_us = (now - t0) // 1000  # stamped at capture, before the bytes leave
            sent[k] = dev_us
            try:
                os.write(pty_pair.master, glove_frame(k, dev_us))
            except BlockingIOError:
                pass
            k += 1

    writer = threading.Thread(target=glove, daemon=True)
    writer.start()
    try:
        with build_recorder(rig, Clock()) as rec:
            glove_dev = next(d for d in rec.devices if isinstance(d, SerialGlove))
            assert wait_for(lambda: bool(glove_dev.describe()) and all(d.state == "ok" for d in rec.status().devices))
            rec.start()
            first = len(sent)  # frames written so far (a dict the writer grows: not iterated here)
            assert wait_for(lambda: (s := rec.latest(TOPIC)) is not None and marker_of(s.payload.positions) > first + 30)
            summary = rec.stop()
            path = rec.store.root / rec.session / summary.file
    finally:
        stop.set()
        writer.join(2)
    with EpisodeReader(path) as ep:
        offset = ep.meta.clock_offset_ns
        assert ep.meta.devices["right_glove"]["timestamps"] == "device"
        assert ep.devices_at_close["right_glove"] == {"timestamps": "device"}  # still so at the stop
        assert "tracking" not in ep.devices_at_close  # a simulated twin reports nothing
        msgs = list(ep.messages([TOPIC]))
        assert ep.topic_counts()[topics.TRACKING_IMAGE] > 0
    assert len(msgs) >= 30
    for m in msgs:
        dev_us = sent[marker_of(m.payload.positions)]
        true_capture = dev_us * 1000 + t0  # on the host clock, to the microsecond the device stamps
        publish, receipt = m.publish_time_ns - offset, m.log_time_ns - offset
        assert true_capture <= publish <= receipt  # the device's time, never before capture or after receipt
    offsets = {m.publish_time_ns - offset - sent[marker_of(m.payload.positions)] * 1000 for m in msgs}
    assert len(offsets) < len(msgs) / 2  # one estimated offset for runs of frames, not per-frame receipts
