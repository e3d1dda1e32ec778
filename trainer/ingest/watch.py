"""`dexwild process --watch`: processing driven by the ingest server's job table (docs/UPLOAD.md).

One loop, one process per store: claim every queued job in one transaction, run `process_store`
once over the store (its per-episode cache makes the run do only what is new; the datasets and the
report are rebuilt once for the whole batch, as `dexwild process` does), then settle each job:
done, or back to queued with its one-line reason, failed once it has had `max_attempts` tries.

Crash safety comes from what the run already is: an episode's cache record is written last and by
rename, so a killed run's finished episodes are reused and its unfinished ones redone; datasets are
rebuilt whole from the cache and swapped in by rename, so a rerun can neither lose nor count an
episode twice. A watcher killed mid-run leaves its jobs `running`; the next one (holding the store's
processing lock, so it is the only one) puts them back with `requeue_running()` and redoes the batch.
A job claimed more than `max_attempts` times (its watcher died every time) is failed, not retried.
"""
from __future__ import annotations

import fcntl
import logging
import os
import signal
import threading
from collections.abc import Callable
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from trainer.ingest.jobs import IngestDB, Job
from trainer.process.config import ProcessConfig
from trainer.process.runner import ProcessSummary, init_ray, process_store

log = logging.getLogger(__name__)
LOCK_NAME = ".process.lock"
MAX_BACKOFF_S = 600.0  # between runs after failed ones: a full disk is not fixed in seconds


class ProcessingBusy(RuntimeError):
    """Another process holds the store's processing lock; str() names it."""


class Abandon(BaseException):
    """Raised in the main thread by a second SIGINT/SIGTERM during a run. A BaseException, so the
    runner's per-episode `except Exception` cannot take it for a failed episode and cache that."""


class StoreLock:
    """`<store>/.process.lock`, held with flock for the life of a watcher or a `dexwild process` run:
    two of them would write the same cache files and datasets. The kernel drops it when the process
    dies, however it dies, so a killed watcher never blocks the next one."""

    def __init__(self, store: Path, holder: str) -> None:
        self.path = Path(store) / LOCK_NAME
        self.holder = holder
        self._fd: int | None = None

    def acquire(self) -> None:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise ProcessingBusy(f"{self.path.parent}: {other} is processing this store; only one may at a time "
                                 "(stop it first, or let it take the new episodes)") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{self.holder} (pid {os.getpid()})".encode(), 0)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock
            self._fd = None


@dataclass
class WatchConfig:
    interval_s: float = 5.0  # between looks at the job table; also the least time between two runs
    max_attempts: int = 3  # tries per job (a failed run, or a watcher that died during it)
    workers: int = 0  # process_store's: 0 in this process, N local Ray workers
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if not self.interval_s > 0:
            raise ValueError(f"interval must be above 0 seconds, got {self.interval_s}")
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts must be at least 1, got {self.max_attempts}")


@dataclass
class BatchOutcome:
    jobs: list[Job]  # as claimed (attempts counted)
    summary: ProcessSummary | None  # None: the run failed (error) or did not happen (all given up)
    error: str = ""  # why the run itself failed
    done: list[int] = field(default_factory=list)
    retried: dict[int, str] = field(default_factory=dict)  # job id -> reason, queued again
    failed: dict[int, str] = field(default_factory=dict)  # job id -> reason, given up

    def line(self) -> str:
        kinds = [j.kind for j in self.jobs]
        head = f"batch of {len(self.jobs)} jobs ({kinds.count('process')} process, {kinds.count('remove')} remove)"
        if self.summary is not None:
            s = self.summary
            head += (f": processed {s.processed}, from the cache {s.skipped}; {len(s.kept)} kept, "
                     f"{len(s.rejected)} rejected; {len(s.datasets)} datasets")
        elif self.error:
            head += f": run failed: {self.error}"
        tail = f"; jobs done {len(self.done)}, retried {len(self.retried)}, failed {len(self.failed)}"
        notes = sorted(set(self.failed.values()) | set(self.retried.values()))
        if self.summary is not None:  # the batch's own episodes that processing turned down, and why
            rejected = self.summary.rejected
            notes += [f"rejected {j.episode_id}: {'; '.join(rejected[j.episode_id])}"
                      for j in self.jobs if j.kind == "process" and j.episode_id in rejected]
        return head + tail + "".join(f"\n  {n}" for n in notes)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())[:500]


def job_error(job: Job, summary: ProcessSummary, db: IngestDB) -> str:
    """'' when the run did what the job asks, else why not. The run covers the whole raw store, so
    a job is checked against the store's state now, not replayed."""
    rec = db.episode(job.episode_id)
    stored = rec is not None and rec.state == "stored"
    present = job.episode_id in summary.outcomes
    if job.kind == "process":
        if present or not stored:  # processed (kept or rejected: the report says), or deleted since
            return ""
        why = next((p for p in summary.invalid_manifests if job.episode_id in p), "no manifest of it in raw/")
        return f"episode {job.episode_id} is stored but the run did not find it: {_one_line(why)}"
    if job.kind == "remove":
        if present and not stored:
            return f"episode {job.episode_id} was deleted but is still in the raw store ({rec.path if rec else '?'})"
        return ""  # out of the datasets, or stored again since (its own process job follows)
    return f"unknown job kind {job.kind!r}"


def settle(db: IngestDB, outcome: BatchOutcome, jobs: list[Job], errors: dict[int, str], max_attempts: int) -> None:
    """Each job done, queued again with its reason, or failed once its attempts are spent."""
    for job in jobs:
        error = errors.get(job.job_id, "")
        if not error:
            db.finish(job.job_id)
            outcome.done.append(job.job_id)
        elif job.attempts >= max_attempts:
            outcome.failed[job.job_id] = f"{error} (gave up after {job.attempts} attempts)"
            db.finish(job.job_id, outcome.failed[job.job_id])
        else:
            db.retry(job.job_id, error)
            outcome.retried[job.job_id] = error


def run_batch(store: Path, db: IngestDB, config: ProcessConfig, watch: WatchConfig,
              guard: Callable[[], object] = nullcontext) -> BatchOutcome | None:
    """Claim every queued job, run once, settle them; None when nothing was queued. `guard`: a
    context manager around the run only (the watcher's: a second signal may abandon it there)."""
    jobs = db.claim_all()
    if not jobs:
        return None
    outcome = BatchOutcome(jobs, None)
    # Claimed more often than allowed only if the watcher died during every try: failed with that
    # reason (visible in the job table) instead of being run again.
    worn = [j for j in jobs if j.attempts > watch.max_attempts]
    for j in worn:
        outcome.failed[j.job_id] = f"the processing run ended without an answer in each of {j.attempts - 1} attempts"
        db.finish(j.job_id, outcome.failed[j.job_id])
    live = [j for j in jobs if j not in worn]
    if not live:
        return outcome
    try:
        with guard():
            outcome.summary = process_store(store, config, workers=watch.workers, ray_address=watch.ray_address,
                                            progress=False)
    except Exception as e:  # the run as a whole (a full disk, a Ray failure): each of its jobs retried
        log.error("processing run failed", exc_info=True)
        outcome.error = _one_line(f"{type(e).__name__}: {e}")
        errors = {j.job_id: f"the processing run failed: {outcome.error}" for j in live}
    else:
        errors = {j.job_id: job_error(j, outcome.summary, db) for j in live}
    settle(db, outcome, live, errors, watch.max_attempts)
    return outcome


class Watcher:
    """The loop of `dexwild process --watch`. SIGINT/SIGTERM: the run under way finishes and its
    jobs are settled, then it exits (0); a second signal abandons the run (its jobs queued again,
    exit 130). Idle, it exits at once."""

    def __init__(self, store: Path, config: ProcessConfig, watch: WatchConfig,
                 out: Callable[[str], None] = lambda s: print(s, flush=True)) -> None:
        self.store = Path(store)
        self.config = config
        self.watch = watch
        self.out = out
        self.stop = threading.Event()
        self._in_run = False

    def run(self) -> int:
        """ProcessingBusy (one line) when another watcher or `dexwild process` holds the store."""
        lock = StoreLock(self.store, "dexwild process --watch")
        lock.acquire()
        db = IngestDB(self.store)
        try:
            requeued = db.requeue_running()  # ours alone now: left by a watcher that died
            if self.watch.workers or self.watch.ray_address:
                init_ray(max(1, self.watch.workers), self.watch.ray_address)  # before our handlers: it sets one
            self.out(f"watching {self.store} for jobs every {self.watch.interval_s:g} s"
                     + (f"; {requeued} jobs left running by an earlier watcher queued again" if requeued else ""))
            return self._loop(db)
        finally:
            db.close()
            lock.release()

    def _loop(self, db: IngestDB) -> int:
        failures = 0
        previous = self._install()
        try:
            while not self.stop.is_set():
                try:
                    outcome = run_batch(self.store, db, self.config, self.watch, self._abandonable)
                except (Abandon, KeyboardInterrupt, SystemExit):
                    n = db.requeue_running()
                    self.out(f"abandoned the run; its {n} jobs are queued again")
                    return 130
                if outcome is not None:
                    self.out(outcome.line())
                    failures = min(failures + 1, 16) if outcome.error else 0  # the wait is capped anyway
                self.stop.wait(min(MAX_BACKOFF_S, self.watch.interval_s * 2 ** failures))
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        self.out("stopped")
        return 0

    @contextmanager
    def _abandonable(self) -> Iterator[None]:
        self._in_run = True
        try:
            yield
        finally:
            self._in_run = False

    def _install(self) -> dict[int, object]:
        if threading.current_thread() is not threading.main_thread():
            return {}  # signal handlers live in the main thread only; a caller elsewhere sets stop
        return {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _on_signal(self, signum: int, frame: object) -> None:
        if self.stop.is_set() and self._in_run:
            raise Abandon()
        self.stop.set()
        if self._in_run:
            self.out(f"{signal.Signals(signum).name}: finishing this run, then stopping (again to abandon it)")
