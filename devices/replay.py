"""Replay: a recorded episode played back as the live devices that recorded it.

`load_replay(path)` reads an episode file (through contract.reader.EpisodeReader: summary, CRCs,
metadata) and sorts its topics by the device that published them, using the episode's device list
(kind, side, role, fps) and the topic naming rules of contract.topics. `Replay.devices(clock, ...)`
then makes one ReplayDevice per original device, with the original's name, so a recorder, its GUI
and the pipeline see the rig that recorded the episode.

Timing. Every original time t (Unix ns of the old session) maps onto the new clock as
    M(t) = E + (t - S) / speed
where S is the episode start and E the replay's start on the new clock (the device's first open,
plus `lead_s`). A message logged at L and published (captured) at P is delivered at M(L) with
capture time M(P): the receipt minus the original (L - P) delay, scaled like every other interval.
On a VirtualClock at speed 1 the replayed stamps are the original ones shifted by a constant.
Messages of one device logged at the same instant (a tracking frame and its ground truth) come in
one read, as they did. Latched topics (/tracking/calibration, and a stereo camera's
/tracking/calibration_right) are sent latched at every open.

With `lead_s > 0` the device delivers its first messages at once on open (the "cue": previews and
health show it while the replay waits to begin), then plays from E = open + lead_s; the timed
replay uses this so its first episode starts exactly at the original start. At the end of the file
a device stops delivering (health goes stale), or, with `loop`, plays the file again: pass k is
shifted by k x `Replay.loop_ns` (episode start to last message, plus the fastest frame period).

The file is data from whoever wrote it: names are checked where they enter, and a corrupt chunk or
message mid-file is a DeviceError (counted, reason in health); the device then resumes where the
replay's clock is, past the bad part.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Iterator

from mcap.reader import make_reader

from contract import codec, topics
from contract.metadata import EpisodeMeta
from contract.names import UnsafeName, check_label
from contract.reader import EpisodeReader, EpisodeReadError
from contract.samples import CameraIntrinsics, JointPositions, JpegImage, JsonRecord, Pose, Skeleton
from devices.base import Device, DeviceError, Reading, TopicInfo
from devices.clock import Clock

LATCHED_TOPICS = frozenset({topics.TRACKING_CALIBRATION, topics.TRACKING_CALIBRATION_RIGHT})
EXTRA_DEVICE = "replay"  # the device that replays topics no known device publishes
SLICE_NS = 100_000_000  # a read returns at least this often, so its runner notices a stop
MAX_SPEED = 1000.0
MAX_FPS = 1000.0  # a metadata fps above this (or not a number) is not believed: the rate is measured
_SIDES = ("left", "right")
_ROLES = ("thumb", "pinky")
_TOPIC = re.compile(r"/[A-Za-z0-9_][A-Za-z0-9_./-]{0,199}")

Slot = tuple[str, ...]  # ("palm_camera", side, role), ("glove", side), ("tracking_camera",), ("robot", side)


class ReplayError(ValueError):
    """The file cannot be replayed (missing, corrupt, not an episode); str() is one line."""


def _topic_slots() -> dict[str, tuple[Slot, type]]:
    """Every topic a known device publishes -> (the device's slot, payload type)."""
    out: dict[str, tuple[Slot, type]] = {
        topics.TRACKING_IMAGE: (("tracking_camera",), JpegImage),
        topics.TRACKING_CALIBRATION: (("tracking_camera",), CameraIntrinsics),
        topics.TRACKING_CALIBRATION_RIGHT: (("tracking_camera",), CameraIntrinsics),  # a stereo camera's right eye
    }
    for s in _SIDES:
        for r in _ROLES:
            out[topics.palm_image(s, r)] = (("palm_camera", s, r), JpegImage)
        out[topics.glove_skeleton(s)] = (("glove", s), Skeleton)
        out[topics.sim_glove_keypoints(s)] = (("glove", s), Skeleton)
        out[topics.sim_wrist_pose(s)] = (("tracking_camera",), Pose)
        out[topics.sim_cube_visibility(s)] = (("tracking_camera",), JsonRecord)
        out[topics.robot_ee_pose(s)] = (("robot", s), Pose)
        out[topics.robot_hand_joints(s)] = (("robot", s), JointPositions)
    return out


TOPIC_SLOTS = _topic_slots()


def _slot_of(info: dict[str, Any]) -> Slot | None:
    """The slot of a device entry of the episode metadata; None for a kind we do not know."""
    kind, side, role = info.get("kind"), info.get("side"), info.get("role")
    if kind == "tracking_camera":
        return ("tracking_camera",)
    if kind == "palm_camera" and side in _SIDES and role in _ROLES:
        return ("palm_camera", side, role)
    if kind in ("glove", "robot") and side in _SIDES:
        return (kind, side)
    return None


def _default_name(slot: Slot) -> str:
    """A name for a device the metadata does not list (episodes written by other programs)."""
    return {"tracking_camera": "tracking", "palm_camera": "{1}_palm_{2}", "glove": "{1}_glove",
            "robot": "{1}_robot"}[slot[0]].format(*slot)


def _slot_info(slot: Slot) -> dict[str, Any]:
    info: dict[str, Any] = {"kind": slot[0]}
    if len(slot) > 1:
        info["side"] = slot[1]
    if len(slot) > 2:
        info["role"] = slot[2]
    return info


@dataclass(frozen=True)
class ReplayDeviceSpec:
    """One original device: its name, its metadata entry, and the topics it published (rates at speed 1)."""

    name: str
    info: dict[str, Any]
    stream: tuple[TopicInfo, ...] = ()
    latched: tuple[TopicInfo, ...] = ()


@dataclass(frozen=True)
class Replay:
    """An episode file, ready to be played as devices."""

    path: Path
    meta: EpisodeMeta
    start_ns: int  # S: the episode's start (Unix ns of the old session)
    end_ns: int  # the last message's log time
    specs: tuple[ReplayDeviceSpec, ...]
    counts: dict[str, int]
    skipped: tuple[str, ...] = field(default=())  # what in the file was left out, and why

    @property
    def loop_ns(self) -> int:
        """One pass of the file: start to last message plus the fastest device's frame period."""
        fps = max((t.rate_hz for s in self.specs for t in s.stream), default=0.0)
        return max(1, self.end_ns - self.start_ns + (int(1e9 / fps) if fps > 0 else 0))

    def devices(self, clock: Clock, speed: float = 1.0, loop: bool = False, lead_s: float = 0.0) -> list[ReplayDevice]:
        if not (0 < speed <= MAX_SPEED) or not math.isfinite(speed):
            raise ReplayError(f"replay speed must be above 0 and at most {MAX_SPEED:g}, got {speed!r}")
        return [ReplayDevice(self, spec, clock, speed, loop, lead_s) for spec in self.specs]

    def device_info(self) -> dict[str, dict[str, Any]]:
        """What the replayed episodes' metadata says of each device: the original's entries."""
        return {s.name: dict(s.info) for s in self.specs}

    def palm_rotations(self) -> dict[str, int]:
        """Palm image topic -> mounting rotation, from the original's metadata (for GUI previews)."""
        out = {}
        for s in self.specs:
            slot, rotation = _slot_of(s.info), s.info.get("rotation", 0)
            if slot is not None and slot[0] == "palm_camera":
                out[topics.palm_image(slot[1], slot[2])] = rotation if rotation in (0, 90, 180, 270) else 0
        return out


def load_replay(path: Path | str) -> Replay:
    """Read an episode file's summary and metadata and sort its topics by device; ReplayError in one line."""
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such episode file")
    try:
        with EpisodeReader(path, ground_truth=True) as reader:
            meta, counts = reader.meta, reader.topic_counts()
            first, last = reader.time_range_ns()
    except EpisodeReadError as e:
        raise ReplayError(f"cannot replay {e}") from None
    except OSError as e:
        raise ReplayError(f"cannot replay {path}: {e.strerror or e}") from None
    start = meta.start_unix_ns or first
    duration_s = max(last - start, 1) / 1e9
    skipped: list[str] = []

    # The devices the metadata lists, by slot (the first of a slot wins: topics are named by slot).
    names: dict[str, dict[str, Any]] = {}
    by_slot: dict[Slot, str] = {}
    for name, info in meta.devices.items():
        try:
            check_label(name, "device name")
            if not name.strip() or not isinstance(info, dict):
                raise UnsafeName(f"device entry {name!r} is not a name with a mapping")
        except UnsafeName as e:
            skipped.append(f"metadata: {e}")
            continue
        names[name] = info
        slot = _slot_of(info)
        if slot is not None:
            by_slot.setdefault(slot, name)

    stream: dict[str, list[TopicInfo]] = {n: [] for n in names}
    latched: dict[str, list[TopicInfo]] = {n: [] for n in names}
    extra = EXTRA_DEVICE if EXTRA_DEVICE not in names else f"{EXTRA_DEVICE}-extra"
    for topic in sorted(counts):
        if not _TOPIC.fullmatch(topic) or ".." in topic:
            skipped.append(f"topic {topic[:60]!r}: not a topic name we replay")
            continue
        known = TOPIC_SLOTS.get(topic)
        if known is None:  # published by no device we know: one extra device replays them all
            owner, kind, rate = extra, object, 0.0
            names.setdefault(extra, {"kind": "replay"})
        else:
            slot, kind = known
            owner = by_slot.get(slot)
            if owner is None:  # a device the metadata does not list: named by the rules of our rigs
                owner = _default_name(slot)
                while owner in names or owner == extra:
                    owner += "-replay"
                names[owner] = _slot_info(slot)
                by_slot[slot] = owner
            fps = names[owner].get("fps")
            good_fps = isinstance(fps, (int, float)) and not isinstance(fps, bool) and 0 < fps <= MAX_FPS
            rate = float(fps) if good_fps else round(max(counts[topic] - 1, 0) / duration_s, 3)
        stream.setdefault(owner, [])
        latched.setdefault(owner, [])
        if topic in LATCHED_TOPICS:
            latched[owner].append(TopicInfo(topic, kind, 0.0))
        else:
            stream[owner].append(TopicInfo(topic, kind, rate))
    specs = tuple(ReplayDeviceSpec(n, names[n], tuple(stream.get(n, [])), tuple(latched.get(n, []))) for n in names)
    return Replay(path, meta, start, last, specs, counts, tuple(skipped))


def _why(e: BaseException) -> str:
    """An exception as one line for health."""
    return " ".join(str(e).split()) or type(e).__name__


@dataclass(frozen=True)
class _Raw:
    topic: str
    log_ns: int
    publish_ns: int
    payload: Any


class ReplayDevice(Device):
    """One original device of a replayed episode: its messages, on `clock`, at their recorded pace / speed."""

    latency_ns = 0  # every reading carries its capture time

    def __init__(self, replay: Replay, spec: ReplayDeviceSpec, clock: Clock, speed: float = 1.0,
                 loop: bool = False, lead_s: float = 0.0) -> None:
        self.replay = replay
        self.spec = spec
        self.name = spec.name
        self.clock = clock
        self.speed = float(speed)
        self.loop = loop
        self.lead_ns = max(0, int(lead_s * 1e9))
        self._stream_topics = [t.topic for t in spec.stream]
        self._has_stream = any(replay.counts.get(t, 0) for t in self._stream_topics)
        self._file: BinaryIO | None = None
        self._iter: Iterator[Any] | None = None
        self._pending: _Raw | None = None  # the first message of the next group (read ahead)
        self._group: list[_Raw] | None = None  # the next group to deliver
        self._ready: list[Reading] = []  # delivered by the next read at once (latched, cue)
        self._epoch: int | None = None  # E: where the replay's start lies on `clock`
        self._cycle = 0  # passes through the file so far (loop)
        self._last_log: int | None = None  # log time of the last group delivered, in this cycle
        self._delivered_in_cycle = False  # this pass delivered something (loop)

    # ---- time mapping ------------------------------------------------------------------------
    def _span(self, original_ns: int) -> int:
        return original_ns if self.speed == 1.0 else int(round(original_ns / self.speed))

    def _due(self, log_ns: int) -> int:
        return self._epoch + self._span(self._cycle * self.replay.loop_ns + log_ns - self.replay.start_ns)

    # ---- Device ----------------------------------------------------------------------------------
    def topics(self) -> list[TopicInfo]:
        return [TopicInfo(t.topic, t.payload_type, t.rate_hz * self.speed) for t in (*self.spec.stream, *self.spec.latched)]

    def describe(self) -> dict:
        return {"replay_of": self.replay.meta.episode_id, "replay_speed": self.speed}

    def open(self) -> None:
        if not self.spec.stream and not self.spec.latched:
            raise DeviceError(f"{self.name}: no messages of this device in {self.replay.path.name}")
        now = self.clock.mono_ns()
        first = self._epoch is None
        if first:
            self._epoch = now + self.lead_ns
        try:
            self._file = open(self.replay.path, "rb")
            reader = make_reader(self._file, validate_crcs=True)
            # Latched messages first, captured at M(P) as the rest (before the start, typically).
            ready = [self._reading(m, self._epoch + self._span(m.publish_ns - self.replay.start_ns), latched=True)
                     for m in self._messages(reader, [t.topic for t in self.spec.latched], None)]
            self._iter = self._messages(reader, self._stream_topics, None if first else self._resume_at(now))
        except Exception as e:  # the file is untrusted input: any failure to read it is the device's error
            self.close()
            raise DeviceError(f"{self.name}: {self.replay.path.name}: {_why(e)}") from None
        self._pending, self._group = None, None
        self._ready = ready
        if first and self.lead_ns:  # the cue: the first frame now, so previews and health show it
            group = self._next_group()
            self._ready += [self._reading(m, now - self._span(m.log_ns - m.publish_ns)) for m in group or []]

    def close(self) -> None:
        self._iter = None
        if self._file is not None:
            self._file.close()
            self._file = None

    def read(self) -> list[Reading]:
        if self._iter is None:
            raise DeviceError(f"{self.name}: not open")
        if self._ready:
            out, self._ready = self._ready, []
            return out
        now = self.clock.mono_ns()
        group = self._next_group()
        if group is None:  # the end of the file (of this pass)
            if self.loop and self._has_stream:
                delivered = self._delivered_in_cycle
                self._restart()
                if delivered:  # else this pass was skipped whole (a reconnect): no busy loop
                    return []
            self.clock.wait_until(now + SLICE_NS)
            return []
        due = self._due(group[0].log_ns)
        if due > now + SLICE_NS:  # far ahead (a slow replay, a gap in the recording): look up meanwhile
            self.clock.wait_until(now + SLICE_NS)
            return []
        self.clock.wait_until(due)
        self._group = None
        self._last_log = group[0].log_ns
        self._delivered_in_cycle = True
        return [self._reading(m, due - self._span(m.log_ns - m.publish_ns)) for m in group]

    # ---- reading the file --------------------------------------------------------------------
    def _reading(self, m: _Raw, capture_ns: int, latched: bool = False) -> Reading:
        return Reading(m.topic, m.payload, capture_ns, latched=latched)

    def _messages(self, reader: Any, wanted: list[str], starting_at: int | None) -> Iterator[_Raw]:
        if not wanted:
            return
        for schema, channel, msg in reader.iter_messages(topics=wanted, starting_at=starting_at, log_time_order=True):
            payload = codec.decode(schema.name if schema else "", channel.message_encoding, msg.data)
            yield _Raw(channel.topic, msg.log_time, msg.publish_time, payload)

    def _next_group(self) -> list[_Raw] | None:
        """The next messages logged at one instant (not consumed); None at the end of the file."""
        if self._group is not None:
            return self._group
        group = [self._pending] if self._pending is not None else []
        self._pending = None
        try:
            for m in self._iter:
                if group and m.log_ns != group[0].log_ns:
                    self._pending = m
                    break
                group.append(m)
        except Exception as e:  # a corrupt chunk or message: reconnecting resumes past it
            raise DeviceError(f"{self.name}: {self.replay.path.name}: {_why(e)}") from None
        self._group = group or None
        return self._group

    def _resume_at(self, now: int) -> int:
        """After a reconnect: where in the file the replay's clock is now (what it missed stays missed)."""
        rp = self.replay
        elapsed = now - self._epoch
        position = rp.start_ns + (int(elapsed * self.speed) if elapsed > 0 else 0) - self._cycle * rp.loop_ns
        while self.loop and position >= rp.start_ns + rp.loop_ns:
            self._cycle += 1
            position -= rp.loop_ns
            self._last_log, self._delivered_in_cycle = None, False
        return position if self._last_log is None else max(position, self._last_log + 1)

    def _restart(self) -> None:
        """Loop: the next pass through the file (pass k is shifted by k x Replay.loop_ns)."""
        self._cycle += 1
        self._last_log, self._delivered_in_cycle = None, False
        self._pending, self._group = None, None
        try:
            self._file.seek(0)  # the reader checks the magic where the file stands
            self._iter = self._messages(make_reader(self._file, validate_crcs=True), self._stream_topics, None)
        except Exception as e:
            raise DeviceError(f"{self.name}: {self.replay.path.name}: {_why(e)}") from None
