"""The Manus glove adapter on real ZMQ sockets on loopback (the wire format alone: tests/test_manus_wire.py).

The bridge's messages are built from the simulated hand as its SDK client prints them
(tests/manus_helpers.py), so every test checks the round trip: the skeleton the adapter publishes
equals the simulated one to the printing's precision. Sockets need a live clock; nothing
here asserts how long anything took (waits have generous limits only so that a failure ends).
"""
from __future__ import annotations

import dataclasses

import json
import logging
import threading
import time

import numpy as np
import pytest
import zmq

from app.config import load_rig_config
from app.wiring import build_recorder
from contract import topics as T
from contract.skeleton import NUM_NODES
from devices.base import DeviceError
from devices.clock import Clock
from devices.config import GloveConfig
from devices.manus import ManusGlove
from devices.registry import DeviceContext, MissingDriver, make_device
from devices.runner import DeviceRunner
from devices.sim.hand_model import hand_skeleton
from recorder.timed import wait_until_ready
from tests.conftest import official_messages, official_summary
from tests.manus_helpers import ATOL, HUBS, assert_simulated, glove, message, with_field

WAIT_S = 15.0  # a limit for waits that should end at once: only so that a failure ends


def assert_reading(reading, side: str, g: float) -> None:
    assert reading.topic == T.glove_skeleton(side) and reading.payload.frame_id == T.wrist_frame(side)
    assert reading.capture_mono_ns is None  # no timestamp on the wire: receipt minus latency
    assert_simulated(reading.payload.positions, reading.payload.orientations, side, g)


class Publisher:
    """The bridge's end: a PUSH socket bound on loopback (a fresh port, or `port` once it is free)."""

    def __init__(self, port: int | None = None) -> None:
        self.sock = zmq.Context.instance().socket(zmq.PUSH)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SNDTIMEO, int(WAIT_S * 1000))  # a send waits for the adapter to connect
        if port is None:
            self.port = self.sock.bind_to_random_port("tcp://127.0.0.1")
        else:
            self.port = port
            deadline = time.monotonic() + WAIT_S
            while True:  # the old socket's port is released by ZMQ's I/O thread, a moment after close
                try:
                    self.sock.bind(f"tcp://127.0.0.1:{port}")
                    break
                except zmq.ZMQError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.01)
        self.address = f"tcp://127.0.0.1:{self.port}"

    def send(self, raw: bytes) -> None:
        self.sock.send(raw)

    def close(self) -> None:
        self.sock.close(linger=0)


class Repeater(threading.Thread):
    """Sends one message (or message k of a sequence) every `period_s` until stopped."""

    def __init__(self, pub: Publisher, make, period_s: float = 0.01) -> None:
        super().__init__(daemon=True)
        self.pub, self.make, self.period_s = pub, make, period_s
        self.stop_event = threading.Event()
        self.sent = 0

    def run(self) -> None:
        next_t = time.monotonic()
        while not self.stop_event.is_set():
            try:
                self.pub.send(self.make(self.sent))
                self.sent += 1
            except zmq.ZMQError:  # no adapter connected right now (it is reconnecting): try again
                pass
            next_t += self.period_s
            self.stop_event.wait(max(0.0, next_t - time.monotonic()))

    def stop(self) -> None:
        self.stop_event.set()
        self.join(WAIT_S)


class Sink:
    """A DeviceRunner's sink that the test can wait on."""

    def __init__(self) -> None:
        self.readings: list = []
        self.cond = threading.Condition()

    def __call__(self, device, reading, receipt_ns: int) -> None:
        with self.cond:
            self.readings.append(reading)
            self.cond.notify_all()

    def wait_for(self, n: int) -> list:
        with self.cond:
            assert self.cond.wait_for(lambda: len(self.readings) >= n, WAIT_S), f"{len(self.readings)} of {n} readings"
            return list(self.readings)


def next_reading(device: ManusGlove):
    """The device's next reading (read() returns [] after a short poll without one)."""
    deadline = time.monotonic() + WAIT_S
    while not (readings := device.read()):
        assert time.monotonic() < deadline, f"{device.name}: no reading within {WAIT_S} s"
    (reading,) = readings
    return reading


def until(predicate, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not predicate():
        assert time.monotonic() < deadline, f"not within {WAIT_S} s: {what}"
        time.sleep(0.01)


def free_address() -> str:
    """A loopback address nobody listens on."""
    s = zmq.Context.instance().socket(zmq.PUSH)
    port = s.bind_to_random_port("tcp://127.0.0.1")
    s.close(linger=0)
    return f"tcp://127.0.0.1:{port}"


def test_one_glove_publishes_every_message_as_our_skeleton():
    pub = Publisher()
    right = glove(pub.address, serial="45A7FC8F")  # serials compare case-insensitively
    right.open()
    try:
        levels = np.linspace(0.0, 1.0, 30)
        for g in levels:
            pub.send(message(("45a7fc8f", "right", g)))
        for g in levels:
            assert_reading(next_reading(right), "right", g)
        info = right.describe()
        assert info["skeletons"] == 30 and info["timestamps"] == "receipt" and info["bone_axis_cos"] > 0.999
        assert info["bridge_stats"]["messages"] == 30 and info["serial_seen"] == "45a7fc8f"
        json.dumps(info)  # goes into the episode metadata
    finally:
        right.close()
        pub.close()


def test_two_gloves_of_one_message_each_reach_their_own_adapter_through_one_socket():
    pub = Publisher()
    left = glove(pub.address.replace("127.0.0.1", "localhost"), "b8852964", "left")  # one bridge, two spellings
    right = glove(pub.address, "6bb82ce1", "right")
    assert left.hub is right.hub
    clock = Clock()
    sinks = {"left": Sink(), "right": Sink()}
    runners = [DeviceRunner(d, sinks[d.cfg.side], clock, reconnect_s=0.1) for d in (left, right)]
    for r in runners:
        r.start()
    try:  # both open first: skeletons of a glove not open yet are not kept for it
        until(lambda: all(r.health().connected for r in runners), "both gloves open")
        n = 90
        for k in range(n):  # block order varies: the serial, not the position, says whose it is
            a, b = ("6bb82ce1", "right", k / n), ("b8852964", "left", 1 - k / n)
            pub.send(message(*((a, b) if k % 2 else (b, a))))
        for side, level in (("right", lambda k: k / n), ("left", lambda k: 1 - k / n)):
            readings = sinks[side].wait_for(n)
            assert len(readings) == n  # a second PULL socket would have taken half of them
            for k, reading in enumerate(readings):
                assert_reading(reading, side, level(k))
    finally:
        for r in runners:
            r.stop()
        pub.close()
    assert left.hub.snapshot()["messages"] == n and left._sub is None and left.hub._socket is None


def test_a_glove_without_serial_takes_the_only_glove_of_single_glove_messages():
    pub = Publisher()
    anyone = glove(pub.address, serial=None, silence_s=0.3)
    anyone.open()
    try:
        pub.send(message(("c0ffee01", "right", 0.25)))
        assert_reading(next_reading(anyone), "right", 0.25)
        assert anyone.describe()["serial_seen"] == "c0ffee01"
        two = Repeater(pub, lambda k: message(("c0ffee01", "right", 0.5), ("c0ffee02", "left", 0.5)))
        two.start()
        with pytest.raises(DeviceError, match=r"two gloves per message \(c0ffee01, c0ffee02\): set `serial`"):
            while True:
                anyone.read()
        two.stop()
    finally:
        anyone.close()
        pub.close()


def test_bad_input_is_counted_reported_once_and_the_stream_goes_on(caplog):
    caplog.set_level(logging.WARNING, logger="devices.manus")
    pub = Publisher()
    right = glove(pub.address)
    right.open()
    nan_block = with_field(9, "nan")
    angles = ",".join(["10.0"] * 40).encode()
    junk = [b"\xff\xfe\x00", b"hello", b",".join([b"1.0"] * 175), nan_block, message(("deadbeef", "left", 0.5)),
            angles, b"", with_field(0, "bad serial")]
    try:
        levels = np.linspace(0.1, 0.9, 12)
        for round_, g in enumerate(levels):
            for raw in junk if round_ % 3 == 0 else junk[:2]:
                pub.send(raw)
            pub.send(message(("45a7fc8f", "right", g)))
        for g in levels:  # every good message, in order, nothing else
            assert_reading(next_reading(right), "right", g)
        info = right.describe()
        stats = info["bridge_stats"]
        rounds = len(range(0, 12, 3))
        assert stats["bad"] == {"not_utf8": 12, "field_count": 12 + 2 * rounds, "bad_serial": rounds}
        assert stats["unknown_serials"] == {"deadbeef": rounds} and stats["joint_angle_messages"] == rounds
        assert info["rejected"] == {"non_finite": rounds} and info["skeletons"] == 12
        unknown = [r for r in caplog.records if "deadbeef" in r.getMessage()]
        assert len(unknown) == 1 and "no glove of the rig config names" in unknown[0].getMessage()
    finally:
        right.close()
        pub.close()


@pytest.mark.parametrize("problem, reason", [
    (None, "no message from the Manus bridge at tcp://127.0.0.1:"),
    (lambda k: message(("deadbeef", "right", 0.5)), "sends glove deadbeef (check `serial` in the rig config)"),
    (lambda k: ",".join(["12.5"] * 40).encode(), "sends joint angles (40 values, Manus ergonomics)"),
    (lambda k: b"\x80garbage", "no usable message from the bridge"),
    (lambda k: with_field(3, "nan"), "every skeleton of glove 45a7fc8f refused"),
])
def test_a_persistent_problem_raises_device_error_with_its_reason(problem, reason):
    pub = Publisher() if problem is not None else None
    right = glove(pub.address if pub else free_address(), silence_s=0.3)
    sender = Repeater(pub, problem) if pub else None
    right.open()
    try:
        if sender:
            sender.start()
        with pytest.raises(DeviceError) as info:
            while True:
                right.read()
        assert str(info.value).startswith("right_glove: ") and reason in str(info.value)
    finally:
        if sender:
            sender.stop()
        right.close()
        if pub:
            pub.close()


def test_the_bridge_stopping_and_restarting_is_survived():
    pub = Publisher()
    right = glove(pub.address, silence_s=0.3)
    sink = Sink()
    runner = DeviceRunner(right, sink, Clock(), reconnect_s=0.1)
    runner.start()
    try:
        for k in range(20):
            pub.send(message(("45a7fc8f", "right", k / 100)))
        sink.wait_for(20)
        pub.close()  # the SDK client quits
        until(lambda: runner.health().state == "disconnected", "the glove shown disconnected")
        health = runner.health()
        assert health.errors >= 1 and "no message from the Manus bridge" in health.last_error
        pub = Publisher(pub.port)  # ... and starts again on its port
        for k in range(20, 40):
            pub.send(message(("45a7fc8f", "right", k / 100)))
        readings = sink.wait_for(40)
        for k, reading in enumerate(readings):
            assert_reading(reading, "right", k / 100)
        until(lambda: runner.health().connected, "the glove connected again")
    finally:
        runner.stop()
        pub.close()


def test_the_driver_is_registered_and_bad_configs_show_in_health():
    ctx = DeviceContext(clock=Clock(), sides=("right",))
    cfg = GloveConfig(name="right_glove", side="right", driver="manus", address="tcp://127.0.0.1:8000", serial="ab")
    assert isinstance(make_device(cfg, ctx), ManusGlove)
    bad = GloveConfig(name="right_glove", side="right", driver="manus", address="localhost:8000")
    device = make_device(bad, ctx)
    assert isinstance(device, MissingDriver)
    with pytest.raises(DeviceError, match="right_glove: the Manus bridge address must be"):
        device.open()
    address = free_address()
    first, second = glove(address, "ab", name="one"), glove(address, "AB", name="two")
    first.open()
    try:
        with pytest.raises(DeviceError, match="two: glove ab at .* is already read by one"):
            second.open()
    finally:
        first.close()
    assert HUBS.get(address, None)._socket is None  # the last glove closed the socket


def test_the_recorder_records_a_real_manus_glove_beside_simulated_devices(tmp_path):
    """A LEAP Hand teleoperation rig: the robot simulated, the glove real (driver manus) on a bridge
    pushing at 120 Hz; every message pushed during the episode is in the file, once, in order."""
    pub = Publisher()
    rig_path = tmp_path / "rig.yaml"
    rig_path.write_text(f"""
rig: {{id: manus-e2e, embodiment: robot}}
data_root: data
create_data_root: true
session: {{collectors: [operator], locations: [Lab], tasks: [pour]}}
devices:
  - {{kind: robot, name: right_robot, simulated: true, side: right, hand: leap_v2, fps: 30}}
  - {{kind: glove, name: right_glove, side: right, driver: manus, address: "{pub.address}",
      serial: 45A7FC8F, fps: 120, latency_ms: 5}}
""", encoding="utf-8")
    rig = load_rig_config(rig_path)
    steps = 1000
    table = np.stack([hand_skeleton(s / steps, "right")[0] for s in range(steps)])
    sender = Repeater(pub, lambda k: message(("45A7FC8F", "right", (k % steps) / steps)), period_s=1 / 120)
    sender.start()
    try:
        with build_recorder(rig) as rec:
            assert wait_until_ready(rec, WAIT_S), rec.status().devices
            device = next(d for d in rec.devices if d.name == "right_glove")
            assert isinstance(device, ManusGlove)
            rec.start()
            first = device.stats.skeletons
            until(lambda: device.stats.skeletons >= first + 120, "a second of glove data")
            summary = rec.stop()
            path = rec.store.root / rec.session / summary.file
    finally:
        sender.stop()
        pub.close()
    topics, metadata, _ = official_summary(path)
    assert topics["/right/robot/hand_joints"] > 0 and topics[T.glove_skeleton("right")] >= 120
    recorded = []
    for topic, log_time, publish_time, msg in official_messages(path):
        if topic == T.glove_skeleton("right"):
            assert log_time - publish_time == 5_000_000  # no capture time: receipt minus latency_ms
            assert msg.frame_id == "right_wrist" and len(msg.poses) == NUM_NODES
            p = np.array([[q.position.x, q.position.y, q.position.z] for q in msg.poses])
            diff = np.abs(table - p).max(axis=(1, 2))
            assert diff.min() < ATOL, "the recorded skeleton is a simulated one"
            recorded.append(int(diff.argmin()))
    assert len(recorded) == topics[T.glove_skeleton("right")]
    assert set(np.diff(recorded) % steps) == {1}, "every pushed message once, in order: the pushed rate"
    info = json.loads(metadata["episode"]["devices"])["right_glove"]
    assert info["timestamps"] == "receipt" and info["bridge"] == pub.address and info["serial"] == "45A7FC8F"


def test_a_rigs_gloves_share_one_bridge_socket_and_two_rigs_do_not(tmp_path):
    from app.config import load_rig_config
    from app.wiring import build_devices
    from tests.conftest import CONFIGS

    rig = load_rig_config(CONFIGS / "sim-bimanual.yaml", tmp_path / "d")
    rig.devices = [d for d in rig.devices if isinstance(d, GloveConfig)]
    rig.devices = [dataclasses.replace(d, simulated=False, serial=f"{d.side}1") for d in rig.devices]
    left, right = build_devices(rig, Clock())
    assert isinstance(left, ManusGlove) and left.hub is right.hub  # one PULL socket for the address
    other, _ = build_devices(rig, Clock())
    assert other.hub is not left.hub  # no process-wide state: each rig owns its connections
