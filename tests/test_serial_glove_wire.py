"""The serial glove's wire, without a port: our framing byte for byte (any chunking, garbage, bad
CRCs, corrupt lengths), the skeleton payload, and the device clock mapped onto the host's. The adapter
on a real pseudo-terminal is tests/test_serial_glove.py."""
from __future__ import annotations

import numpy as np
import pytest

from devices.serial_glove import (
    SKELETON_PAYLOAD_SIZE,
    PayloadError,
    decode_skeleton_payload,
    encode_skeleton_payload,
)
from devices.serial_link import (
    HEADER_SIZE,
    MAX_PAYLOAD,
    DeviceClockMapper,
    Frame,
    FrameDecoder,
    crc32,
    encode_frame,
)
from devices.sim.hand_model import hand_skeleton
from tests.serial_glove_helpers import glove_frame

# docs/devices/serial.md's example: type 0x7F, seq 1, device time 1 s, payload 01 02 03 04.
DOC_EXAMPLE = bytes.fromhex("a55a017f040001004042 0f0000000000 01020304 d71963aa")


# ---- framing --------------------------------------------------------------------------------
def test_the_crc_is_crc32_and_the_documented_example_frame_is_what_the_encoder_writes():
    assert crc32(b"123456789") == 0xCBF43926  # CRC-32/ISO-HDLC check value
    assert encode_frame(0x7F, 1, 1_000_000, b"\x01\x02\x03\x04") == DOC_EXAMPLE
    (frame,) = FrameDecoder().feed(DOC_EXAMPLE)
    assert frame == Frame(0x7F, 1, 1_000_000, b"\x01\x02\x03\x04")
    assert len(glove_frame(0, 0)) == HEADER_SIZE + SKELETON_PAYLOAD_SIZE + 4 == 724
    with pytest.raises(ValueError):
        encode_frame(1, 0, -1, b"")


def _frames(n: int, rng: np.random.Generator) -> list[tuple[int, int, bytes]]:
    return [(int(rng.integers(0, 256)), k, rng.bytes(int(rng.integers(0, 900)))) for k in range(n)]


def test_any_chunking_of_the_stream_gives_the_same_frames(rng):
    sent = _frames(40, rng)
    stream = b"".join(encode_frame(t, k, 10 * k, p) for t, k, p in sent)
    for cuts in ([1] * len(stream), rng.integers(1, 700, 400).tolist()):
        dec, got, i = FrameDecoder(), [], 0
        for size in cuts:
            got += dec.feed(stream[i:i + size])
            i += size
        got += dec.feed(stream[i:])
        assert [(f.type, f.seq, f.payload) for f in got] == sent
        assert dec.stats.discarded_bytes == 0 and dec.pending == 0


def test_garbage_between_frames_is_discarded_and_counted_even_when_it_holds_sync_bytes(rng):
    sent = _frames(30, rng)
    stream, garbage = bytearray(), 0
    for t, k, p in sent:
        junk = rng.bytes(int(rng.integers(0, 60)))
        if k % 3 == 0:  # a false sync and the start of a plausible header
            junk += b"\xa5\x5a\x01" + rng.bytes(5)
        stream += junk + encode_frame(t, k, k, p)
        garbage += len(junk)
    dec = FrameDecoder()
    got = [f for i in range(0, len(stream), 97) for f in dec.feed(stream[i:i + 97])]
    assert [f.payload for f in got] == [p for _, _, p in sent]
    assert dec.stats.discarded_bytes == garbage and dec.stats.frames == 30


def test_a_bad_crc_drops_only_that_frame():
    a, b, c = (encode_frame(1, k, k, bytes([k]) * 100) for k in range(3))
    broken = bytearray(b)
    broken[HEADER_SIZE + 50] ^= 0x01
    dec = FrameDecoder()
    got = dec.feed(a + bytes(broken) + c)
    assert [f.seq for f in got] == [0, 2]
    assert dec.stats.bad_crc == 1 and dec.stats.discarded_bytes == len(b)


def test_an_oversize_length_or_unknown_version_is_rejected_at_once_without_holding_frames_back():
    good = encode_frame(1, 7, 7, b"ok")
    oversize = bytearray(encode_frame(1, 0, 0, b""))
    oversize[4:6] = (MAX_PAYLOAD + 1).to_bytes(2, "little")
    v2 = encode_frame(1, 0, 0, b"", version=2)
    dec = FrameDecoder()
    assert [f.seq for f in dec.feed(bytes(oversize) + v2 + good)] == [7]  # in the same feed: no waiting
    assert (dec.stats.oversize, dec.stats.bad_version, dec.stats.last_bad_version) == (1, 1, 2)


def test_a_corrupt_length_costs_a_wait_but_the_frames_it_overlapped_are_found():
    frames = [encode_frame(1, k, k, bytes(200)) for k in range(8)]
    first = bytearray(frames[0])
    first[4:6] = (1500).to_bytes(2, "little")  # claims more than the frames behind it hold
    dec = FrameDecoder()
    got = dec.feed(bytes(first) + b"".join(frames[1:4]))
    assert got == [] and dec.pending > 0  # waiting for the claimed 1500 bytes
    got = dec.feed(b"".join(frames[4:]))
    assert [f.seq for f in got] == list(range(1, 8)) and dec.stats.bad_crc == 1


def test_a_sync_split_across_chunks_is_kept():
    frame = encode_frame(1, 3, 3, b"x")
    dec = FrameDecoder()
    assert dec.feed(b"junk" + frame[:1]) == [] and dec.pending == 1
    assert [f.seq for f in dec.feed(frame[1:])] == [3]
    assert dec.stats.discarded_bytes == 4


# ---- the glove payload ------------------------------------------------------------------------
def test_the_skeleton_payload_round_trips_in_float32_and_bad_payloads_say_why():
    pos, quat = hand_skeleton(0.7, "left")
    side, p, q = decode_skeleton_payload(encode_skeleton_payload("left", pos, quat))
    assert side == "left" and p.shape == (25, 3) and q.shape == (25, 4)
    np.testing.assert_array_equal(p, pos.astype(np.float32)) and np.testing.assert_array_equal(q, quat.astype(np.float32))
    good = bytearray(encode_skeleton_payload("right", pos, quat))
    nan = bytearray(encode_skeleton_payload("right", np.where(np.arange(25)[:, None] == 3, np.nan, pos), quat))
    cases = {
        "node 3 position is not finite": nan,
        "neither 'L' nor 'R'": b"X" + good[1:],
        "24 nodes, expected 25": good[:1] + bytes([24]) + good[2:],
        "expected 704": good[:-4],
        "not a unit quaternion": encode_skeleton_payload("right", pos, quat * 1.1),
        "over 1 m from the wrist": encode_skeleton_payload("right", pos + 2.0, quat),
    }
    for reason, payload in cases.items():
        with pytest.raises(PayloadError, match=reason):
            decode_skeleton_payload(bytes(payload))


# ---- device clock -> host clock --------------------------------------------------------------
def _recorded(n: int, rng: np.random.Generator, jitter_ns: int, offset_ns: int, drift_ppm: float = 0.0,
              device_start_us: int = 123_456_789) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(device_time_us, true capture on the host, receipt) of a 120 Hz glove: receipt = capture +
    a uniform delay in [0, jitter] and now and then a 15 ms USB hiccup."""
    t = 10_000_000_000 + np.arange(n, dtype=np.int64) * 8_333_333  # true captures, host ns
    dev_us = device_start_us + ((t - t[0]) * (1 + drift_ppm * 1e-6) // 1000).astype(np.int64)
    true = dev_us * 1000 + offset_ns + ((t - t[0]) - (dev_us - device_start_us) * 1000)  # drift undone
    delay = rng.integers(0, jitter_ns + 1, n)
    delay[rng.random(n) < 0.02] += 15_000_000
    return dev_us, true, true + delay


@pytest.mark.parametrize("drift_ppm", [0.0, 50.0, -50.0])
def test_mapped_capture_times_are_within_the_jitter_of_the_true_ones(rng, drift_ppm):
    jitter = 3_000_000
    dev_us, true, receipt = _recorded(1200, rng, jitter, offset_ns=-7_000_000_000, drift_ppm=drift_ppm)
    m = DeviceClockMapper()
    mapped = [m.map(int(d), int(r)) for d, r in zip(dev_us, receipt)]
    assert mapped[: m.settle_frames - 1] == [None] * (m.settle_frames - 1) and m.established
    err = np.array(mapped[m.settle_frames:]) - true[m.settle_frames:]
    drift_ns = abs(drift_ppm) * 1e-6 * m.window_ns  # what the device clock drifts within the window
    assert err.min() >= -drift_ns - 1000 and err.max() <= jitter + drift_ns + 1000
    raw = receipt - true
    assert np.abs(err).mean() < raw.mean() / 4  # far better than the receipt times themselves
    assert all(c <= r for c, r in zip(mapped[m.settle_frames:], receipt[m.settle_frames:]))
    assert m.resets == 0


def test_a_device_clock_reset_starts_a_new_estimate_and_a_host_stall_does_not(rng):
    jitter = 2_000_000
    dev_a, true_a, rec_a = _recorded(400, rng, jitter, offset_ns=5_000_000_000)
    # The device reboots: its clock starts again from 0, 100 ms after its last frame.
    dev_b, true_b, rec_b = _recorded(400, rng, jitter, offset_ns=0, device_start_us=0)
    shift = rec_a[-1] + 100_000_000 - true_b[0]
    true_b, rec_b = true_b + shift, rec_b + shift
    m = DeviceClockMapper()
    mapped_a = [m.map(int(d), int(r)) for d, r in zip(dev_a, rec_a)]
    # A 1 s host stall: 120 frames then arrive at once with the next; their device times still map them right.
    rec_a2 = rec_a.copy()
    stall = slice(200, 320)
    rec_a2[stall] = rec_a[320]
    m2 = DeviceClockMapper()
    stalled = [m2.map(int(d), int(r)) for d, r in zip(dev_a, rec_a2)]
    assert m2.resets == 0
    assert np.all(np.abs(np.array(stalled[stall]) - true_a[stall]) <= jitter)
    mapped_b = [m.map(int(d), int(r)) for d, r in zip(dev_b, rec_b)]
    assert m.resets == 1 and mapped_b[: m.settle_frames - 1] == [None] * (m.settle_frames - 1)
    err_b = np.array(mapped_b[m.settle_frames:]) - true_b[m.settle_frames:]
    assert err_b.min() >= 0 and err_b.max() <= jitter
    assert np.abs(np.array(mapped_a[m.settle_frames:]) - true_a[m.settle_frames:]).max() <= jitter
    m.map(int(dev_b[-1]) + 3_600_000_000, int(rec_b[-1]) + 8_000_000)  # an hour ahead in 8 ms
    assert m.resets == 2
