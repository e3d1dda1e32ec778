"""The recorder: device runners -> message cache -> writer thread -> episode files.

Commands (start, stop, delete last, restore) may come from any thread (triggers, stdin, the control
socket, the GUI). Starting and stopping are executed by the writer thread itself, in order with the
data, so the file is only ever touched by one thread. Between episodes there is no work left to do:
the sha256 is computed while writing and the index is small, so stop -> ready is milliseconds.

Every wait here is on the recorder's clock (devices/clock.py): live, or virtual, which runs the
same threads, queues, stamping and writer as fast as the devices can deliver (fast simulation,
and tests that advance time exactly).
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

from contract import quality, topics
from devices.base import Device, Reading
from devices.clock import Clock
from contract.health import DeviceHealth
from devices.runner import DeviceRunner
from recorder.cache import MessageCache, Stamped
from recorder.disk import disk_line, free_text
from recorder.episode import finish_episode
from contract.manifest import STATUS_COMPLETE, Manifest, manifest_path, write_manifest
from contract.metadata import EpisodeMeta
from contract.writer import EpisodeFileWriter
from recorder.lock import DataRootLock
from recorder.messages import (
    CommandRefused,
    EpisodeSummary,
    RecorderSettings,
    RecorderStatus,
    claim_data_root,
    session_name,
)
from recorder.recovery import RecoveryResult, recover_all
from recorder.store import EpisodeStore, StoreError, StoredEpisode
from recorder.tracking_monitor import TrackingMonitor

log = logging.getLogger(__name__)

WRITER_IDLE_S = 0.02  # the writer looks at the disk and its flush timer at least this often
STOP_SETTLE_S = 0.002  # at stop, a reading stamped just before it has this long to reach the queue
DISK_CHECK_S = 1.0


@dataclass
class _Active:
    episode_id: str
    partial: Path
    writer: EpisodeFileWriter
    meta: EpisodeMeta
    start_ns: int
    stop_ns: int | None = None


class Recorder:
    def __init__(self, settings: RecorderSettings, devices: list[Device], clock: Clock | None = None) -> None:
        self.settings = settings
        self.clock = clock or Clock()
        self.store = EpisodeStore(settings.data_root)
        self._lock = DataRootLock(settings.data_root, "recorder")
        self.disk_state = ""  # one line on the disk, set at open()
        self.devices = tuple(devices)
        self._wake = self.clock.event()  # the writer has something to do: data, a command, quit
        self._cache = MessageCache(self._wake)
        for d in devices:
            self._cache.add_source(d.name, int(max(d.expected_rate_hz, 1.0) * settings.queue_seconds) + 4)
        self._runners = [DeviceRunner(d, self._on_reading, self.clock) for d in devices]
        self._requests: queue.Queue[tuple[Callable[[], Any], Future]] = queue.Queue()
        self._writer_thread = self.clock.thread(self._writer_loop, "recorder-writer")
        self._quit = threading.Event()
        self._latched: dict[str, Stamped] = {}
        self._latest: dict[str, Stamped] = {}
        self._window: tuple[int, int | None] | None = None  # (start, stop) log-time window being recorded
        self._episode: _Active | None = None
        self._session = session_name(settings.rig_id)
        self._seq = 0
        # This location's episodes not in the trash, oldest first: "delete last" walks back through
        # them, across sessions (a restart), not only this session's.
        self._stack: list[str] = []
        self._starts: dict[str, int] = {}  # their start times (the stack's order)
        self._passed: set[str] = set()  # of them, those the shared verdict (contract/quality.py) keeps
        self._last: EpisodeSummary | None = None
        self._message = ""
        self._recovered: list[RecoveryResult] = []
        self._count = 0
        self._free_gb = 0.0
        has_tracking = any(t.topic == topics.TRACKING_IMAGE for d in devices for t in d.topics())
        self.tracking = (
            TrackingMonitor(lambda: self._latest.get(topics.TRACKING_IMAGE), tuple(settings.sides), self.clock,
                            stereo=any(t.topic == topics.TRACKING_CALIBRATION_RIGHT for d in devices for t in d.topics()))
            if has_tracking else None
        )
        self.writer_native_id: int | None = None
        self.stop_ready_s: list[float] = []  # stop command -> ready, per episode (for benchmarks)

    # ---- lifecycle -------------------------------------------------------------------------
    def claim(self) -> None:
        """Check the data root (creating it where allowed) and lock it for this recorder's life.
        Raises CannotStart in one line; nothing has started then. open() claims if not yet done."""
        if not self._lock.held:
            claim_data_root(self._lock, self.settings, self._session)

    def open(self) -> list[RecoveryResult]:
        """Claim the data root, recover leftovers of a crash, then start devices and the writer.
        Returns what was recovered. Raises CannotStart (before any device starts)."""
        self.claim()
        self._recovered = recover_all(self.store)
        for r in self._recovered:
            log.warning("%s: %s", r.partial.name, r.reason)
        for problem in self.store.problems:
            log.warning("skipped %s", problem)
        self._load_location()
        if self._stack:  # the card shows the newest episode here, of a session before this one too
            self._last = self._summary_of(self.store.find(self._stack[-1], include_trash=False))
        self._free_gb = self.store.free_gb()
        self.disk_state = disk_line(self.settings.data_root, self.settings.min_free_gb_to_start)
        self._writer_thread.start()
        for r in self._runners:
            r.start()
        if self.tracking is not None:
            self.tracking.start()
        return self._recovered

    def close(self) -> None:
        if not self._writer_thread.is_alive() and self._writer_thread.ident is None:  # never opened
            self._lock.release()
            return
        if self._episode is not None:
            try:
                self.stop()
            except CommandRefused:
                pass
        if self.tracking is not None:
            self.tracking.stop()
        for r in self._runners:
            r.stop()
        self._quit.set()
        self._wake.set()
        if self._writer_thread.is_alive():
            self.clock.join(self._writer_thread, 5.0)
        self._lock.release()

    def __enter__(self) -> Recorder:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def runners(self) -> list[DeviceRunner]:
        return self._runners

    @property
    def session(self) -> str:
        return self._session

    # ---- device threads --------------------------------------------------------------------
    def _on_reading(self, device: Device, reading: Reading, receipt_mono_ns: int) -> None:
        log_ns, pub_ns = self.clock.stamp(receipt_mono_ns, reading.capture_mono_ns, device.latency_ns)
        item = Stamped(reading.topic, reading.payload, log_ns, pub_ns)
        if reading.latched:
            self._latched[reading.topic] = item
        self._latest[reading.topic] = item
        window = self._window
        if window is not None and log_ns >= window[0] and (window[1] is None or log_ns <= window[1]):
            self._cache.put(device.name, item)

    def latest(self, topic: str) -> Stamped | None:
        """The newest reading of a topic, recorded or not (for previews and live tracking)."""
        return self._latest.get(topic)

    # ---- commands (any thread) -------------------------------------------------------------
    def _call(self, fn: Callable[[], Any], timeout: float = 10.0) -> Any:
        if not self._writer_thread.is_alive():
            raise CommandRefused("the recorder is not running")
        fut: Future = Future()
        done = self.clock.event()
        fut.add_done_callback(lambda _: done.set())
        self._requests.put((fn, fut))
        self._wake.set()
        self.clock.wait(done, timeout)  # on the clock: a virtual one moves on while the writer works
        try:
            return fut.result(0)
        except CommandRefused as e:
            self._message = str(e)
            raise

    def start(self) -> str:
        """Start an episode; returns its id. Raises CommandRefused with the reason."""
        return self._call(self._do_start)

    def stop(self) -> EpisodeSummary:
        t0 = time.monotonic()
        ep = self._episode
        if ep is not None and ep.stop_ns is None:
            ep.stop_ns = self.clock.now_unix_ns()
            self._window = (ep.start_ns, ep.stop_ns)
        summary = self._call(lambda: self._do_stop(""))
        self.stop_ready_s.append(time.monotonic() - t0)
        return summary

    def toggle(self) -> str:
        if self._episode is None:
            return f"started {self.start()}"
        return f"stopped {self.stop().episode_id}"

    def delete_last(self) -> str:
        """Move the last episode of this session to the trash; returns its id."""
        return self._call(self._do_delete_last)

    def restore(self, episode_id: str) -> str:
        return self._call(lambda: self._do_restore(episode_id))

    def set_session(self, collector: str, location: str, task: str) -> None:
        def apply() -> None:
            if self._episode is not None:
                raise CommandRefused("stop the episode before changing collector, location or task")
            self.settings.collector, self.settings.location, self.settings.task = collector, location, task
            self._load_location()

        self._call(apply)

    def status(self) -> RecorderStatus:
        ep = self._episode
        drops = self._cache.drops_by_source()
        devices = []
        for r in self._runners:
            h = r.health()
            devices.append(DeviceHealth(**{**asdict(h), "drops": drops.get(h.name, 0)}))
        return RecorderStatus(
            state="recording" if ep is not None else "idle",
            episode_id=ep.episode_id if ep else None,
            elapsed_s=round((self.clock.now_unix_ns() - ep.start_ns) / 1e9, 3) if ep else 0.0,
            collector=self.settings.collector,
            location=self.settings.location,
            task=self.settings.task,
            count_at_location=self._count,
            passed_at_location=len(self._passed),
            episodes_target=self.settings.episodes_target,
            free_gb=round(self._free_gb, 2),
            devices=devices,
            last_episode=self._last,
            message=self._message,
            recovered=[r.reason for r in self._recovered],
            tracking=self.tracking.state() if self.tracking is not None else None,
            deletable=self._stack[-1] if self._stack and ep is None else None,
        )

    # ---- writer thread ---------------------------------------------------------------------
    def _writer_loop(self) -> None:
        self.writer_native_id = threading.get_native_id()
        next_disk_check = 0
        while not (self._quit.is_set() and self._requests.empty()):
            self._wake.clear()  # before looking: whatever arrives from now on sets it again
            self._serve_requests()
            batch = self._cache.take_all()
            ep = self._episode
            if ep is None:
                self.clock.wait(self._wake, WRITER_IDLE_S)
                continue
            try:
                self._write(ep, batch)
                ep.writer.tick()
            except OSError as e:  # disk full or gone: keep what is on disk for recovery
                self._abandon(ep, f"writing failed ({e.strerror or e})")
                continue
            except Exception as e:  # a bug must not take the writer thread (and every later episode) down
                log.exception("writer failed")
                self._abandon(ep, f"recording failed ({type(e).__name__}: {e})")
                continue
            now = self.clock.mono_ns()
            if now >= next_disk_check:
                next_disk_check = now + int(DISK_CHECK_S * 1e9)
                if not ep.writer.on_disk():
                    self._abandon(ep, "the episode file was removed or replaced by another program while recording")
                    continue
                self._free_gb = self.store.free_gb()
                if self._free_gb < self.settings.min_free_gb_while_recording:
                    self._message = (
                        f"disk low: {free_text(self._free_gb)} (minimum {self.settings.min_free_gb_while_recording:g} GB "
                        "while recording); the episode was finished and recording stopped"
                    )
                    self._do_stop("disk low")
                    continue
            self.clock.wait(self._wake, WRITER_IDLE_S)

    def _serve_requests(self) -> None:
        while True:
            try:
                fn, fut = self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                fut.set_result(fn())
            except Exception as e:
                fut.set_exception(e)

    def _write(self, ep: _Active, batch: list[Stamped]) -> None:
        stop = ep.stop_ns
        for item in batch:
            if item.log_time_ns >= ep.start_ns and (stop is None or item.log_time_ns <= stop):
                try:
                    ep.writer.write(item.topic, item.payload, item.log_time_ns, item.publish_time_ns)
                except (TypeError, ValueError) as e:  # a malformed sample: count it, keep recording
                    ep.writer.count_drops(item.topic, 1)
                    self._message = f"{item.topic}: a sample could not be encoded ({e})"
        for topic, n in self._cache.take_drops().items():
            ep.writer.count_drops(topic, n)

    def _abandon(self, ep: _Active, problem: str) -> None:
        """Stop writing an episode that cannot be finished; say truthfully what becomes of it."""
        kept = ep.writer.on_disk()
        ep.writer.abandon()
        self._window = None
        self._episode = None
        if kept:
            self._message = f"{problem}; what was recorded is kept in {ep.partial.name} and will be recovered at the next start"
        else:
            self._message = f"{problem}; the episode file is gone, so this episode is lost"
        log.error("%s: %s", ep.episode_id, self._message)

    def _device_facts(self) -> dict[str, dict]:
        """Per device, what its driver found at run time (Device.describe), for the episode metadata."""
        return {d.name: info for d in self.devices if (info := d.describe())}

    def _do_start(self) -> str:
        if self._episode is not None:
            raise CommandRefused(f"already recording {self._episode.episode_id}")
        self._free_gb = self.store.free_gb()
        need = self.settings.min_free_gb_to_start
        if self._free_gb < need:
            raise CommandRefused(f"disk low: {free_text(self._free_gb)}, {need:g} GB needed to start an episode")
        self._seq += 1
        start_ns = self.clock.now_unix_ns()
        found = self._device_facts()
        try:
            writer = self.settings.open_episode(self.store, self._session, self._seq, self.clock, start_ns, found)
            for item in list(self._latched.values()):  # intrinsics etc. travel in every episode
                writer.write(item.topic, item.payload, start_ns, item.publish_time_ns)
        except OSError as e:
            raise CommandRefused(f"cannot create the episode file: {e.strerror or e}") from None
        episode_id = writer.meta.episode_id
        self._episode = _Active(episode_id, writer.path, writer, writer.meta, start_ns)
        self._window = (start_ns, None)
        self._message = ""
        if self.tracking is not None:
            self.tracking.episode_started()
        return episode_id

    def _do_stop(self, reason: str) -> EpisodeSummary:
        ep = self._episode
        if ep is None:
            raise CommandRefused("not recording")
        stop_ns = ep.stop_ns or self.clock.now_unix_ns()
        ep.stop_ns = stop_ns
        self._window = (ep.start_ns, stop_ns)
        self.clock.sleep(STOP_SETTLE_S)
        try:
            self._write(ep, self._cache.take_all())
            manifest = finish_episode(ep.writer, ep.partial, ep.start_ns, stop_ns, STATUS_COMPLETE, reason,
                                      self._device_facts())
        except OSError as e:
            self._abandon(ep, f"finishing the episode failed ({e.strerror or e})")
            raise CommandRefused(self._message) from None
        self._window = None
        share = self.tracking.episode_stopped() if self.tracking is not None else {}
        verdict = self._judge(manifest, share)
        if ep.meta.location == self.settings.location:
            self._count += 1
            self._stack.append(ep.episode_id)
            self._starts[ep.episode_id] = manifest.start_unix_ns
            if verdict.passes:
                self._passed.add(ep.episode_id)
        self._last = EpisodeSummary(
            ep.episode_id, manifest.file, manifest.duration_s, STATUS_COMPLETE, manifest.drops, reason, share, verdict
        )
        self._episode = None  # last: a status() seeing "idle" sees the new count and last episode too
        return self._last

    def _do_delete_last(self) -> str:
        if self._episode is not None:
            raise CommandRefused("stop the episode before deleting")
        if not self._stack:
            raise CommandRefused(f"no episode recorded at {self.settings.location} to delete")
        episode_id = self._stack[-1]
        try:
            self.store.trash(episode_id)
        except StoreError as e:
            raise CommandRefused(str(e)) from None
        self._stack.pop()
        self._passed.discard(episode_id)
        self._count -= 1
        # The card goes on to the episode before it (the next one a delete would take).
        try:
            self._last = self._summary_of(self.store.find(self._stack[-1], include_trash=False)) if self._stack else None
        except StoreError:
            self._last = None
        return episode_id

    def _do_restore(self, episode_id: str) -> str:
        try:
            entry = self.store.restore(episode_id)
        except StoreError as e:
            raise CommandRefused(str(e)) from None
        if entry.manifest.meta.get("location") == self.settings.location:
            self._count += 1
            self._stack.append(episode_id)
            self._starts[episode_id] = entry.manifest.start_unix_ns
            self._stack.sort(key=self._start_of)
            if self._verdict_of(entry.manifest).passes:
                self._passed.add(episode_id)
            if self._stack[-1] == episode_id:
                self._last = self._summary_of(entry)
        return episode_id

    # ---- the verdict (contract/quality.py, the server's thresholds) -----------------------------
    def _judge(self, manifest: Manifest, share: dict[str, float | None]) -> quality.Verdict:
        """The verdict on a finished episode from the live estimates, kept in its manifest's `extra`
        so that the counter and the card after a restart judge it the same way."""
        gaps = {s: manifest.topics[t].get("max_gap_ms", 0.0) / 1000.0
                for s in self.settings.sides if (t := topics.glove_skeleton(s)) in manifest.topics}
        verdict = quality.judge(manifest.duration_s, share, gaps, self.settings.quality)
        manifest.extra[quality.LIVE_CHECK] = {"estimate": "recorder", "verdict": verdict.to_dict()}
        try:
            write_manifest(manifest_path(self.store.root / manifest.meta["session"] / manifest.file), manifest,
                           self.settings.file_mode)
        except OSError as e:  # the episode is complete; only the forecast is not kept
            log.warning("%s: verdict not kept in the manifest (%s)", manifest.episode_id, e.strerror or e)
        return verdict

    def _verdict_of(self, manifest: Manifest) -> quality.Verdict:
        return quality.manifest_verdict(manifest.duration_s, manifest.extra, self.settings.quality)

    def _summary_of(self, entry: StoredEpisode) -> EpisodeSummary:
        return EpisodeSummary.of_manifest(entry.manifest, self._verdict_of(entry.manifest))

    def _start_of(self, episode_id: str) -> tuple[int, str]:
        return self._starts.get(episode_id, 0), episode_id

    def _load_location(self) -> None:
        """This location's episodes from the store: the counts and the delete stack."""
        here = [e for e in self.store.episodes()
                if e.manifest.meta.get("location") == self.settings.location and not e.manifest.deleted]
        self._starts = {e.manifest.episode_id: e.manifest.start_unix_ns for e in here}
        self._stack = [e.manifest.episode_id for e in here]  # episodes() sorts by start
        self._passed = {e.manifest.episode_id for e in here if self._verdict_of(e.manifest).passes}
        self._count = len(here)
