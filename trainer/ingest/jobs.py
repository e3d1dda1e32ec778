"""The ingest database (<store>/ingest.sqlite, WAL): episode states and the processing job table.

Episode rows say what the server decided (stored, rejected, deleted) and why. Job rows are the work
the processing side takes: queued -> running -> done | failed. `claim()` moves one job to running in
a single transaction, so two workers never take the same job; a worker that dies leaves its job
running, and `requeue_running()` (at the processing side's start) puts such jobs back. `claim_all()`
takes every queued job at once (one processing run per batch); `retry()` puts a job back after a
failed attempt.
"""
from __future__ import annotations

import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DB_NAME = "ingest.sqlite"
JOB_STATES = ("queued", "running", "done", "failed")
EPISODE_STATES = ("stored", "rejected", "deleted")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS episodes (
    episode_id TEXT PRIMARY KEY,
    state TEXT NOT NULL,
    sha256 TEXT NOT NULL DEFAULT '',
    bytes INTEGER NOT NULL DEFAULT 0,
    reason TEXT NOT NULL DEFAULT '',
    manifest_sha256 TEXT NOT NULL DEFAULT '',
    path TEXT NOT NULL DEFAULT '',
    collector TEXT NOT NULL DEFAULT '',
    location TEXT NOT NULL DEFAULT '',
    task TEXT NOT NULL DEFAULT '',
    device TEXT NOT NULL DEFAULT '',
    updated_unix REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS jobs (
    job_id INTEGER PRIMARY KEY AUTOINCREMENT,
    episode_id TEXT NOT NULL,
    kind TEXT NOT NULL,
    state TEXT NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    error TEXT NOT NULL DEFAULT '',
    created_unix REAL NOT NULL,
    updated_unix REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, job_id);
CREATE INDEX IF NOT EXISTS jobs_by_episode ON jobs (episode_id, job_id);
CREATE INDEX IF NOT EXISTS episodes_by_state ON episodes (state, updated_unix);
"""


@dataclass(frozen=True)
class EpisodeRecord:
    episode_id: str
    state: str  # stored | rejected | deleted
    sha256: str
    bytes: int
    reason: str
    manifest_sha256: str  # sha256 of the manifest file as uploaded (so a re-sent manifest is recognised)
    path: str  # the .mcap in the raw store (or under deleted/)
    collector: str
    location: str
    task: str
    device: str
    updated_unix: float

    def public(self) -> dict[str, Any]:
        return {"episode_id": self.episode_id, "state": self.state, "sha256": self.sha256, "bytes": self.bytes,
                "reason": self.reason, "collector": self.collector, "location": self.location, "task": self.task,
                "device": self.device, "updated_unix": self.updated_unix}


@dataclass(frozen=True)
class Job:
    job_id: int
    episode_id: str
    kind: str  # process (a stored episode to take into the datasets) | remove (an episode deleted)
    state: str
    attempts: int
    error: str
    created_unix: float
    updated_unix: float


class IngestDB:
    """One connection, shared by the server's threads under a lock (sqlite3 objects are not)."""

    def __init__(self, store: Path) -> None:
        Path(store).mkdir(parents=True, exist_ok=True)
        self.path = Path(store) / DB_NAME
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None, timeout=30)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")  # a 'stored' answer must survive a power cut
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _rows(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    # -- episodes ----------------------------------------------------------------------------------

    def episode(self, episode_id: str) -> EpisodeRecord | None:
        rows = self._rows("SELECT * FROM episodes WHERE episode_id = ?", (episode_id,))
        return EpisodeRecord(*rows[0]) if rows else None

    def episodes(self, state: str = "stored") -> list[EpisodeRecord]:
        return [EpisodeRecord(*r) for r in self._rows("SELECT * FROM episodes WHERE state = ? ORDER BY updated_unix, episode_id", (state,))]

    def set_episode(self, rec: EpisodeRecord, job_kind: str | None = None) -> None:
        """Write the episode's row and, in the same transaction, queue its job: both or neither."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.execute("INSERT OR REPLACE INTO episodes VALUES (?,?,?,?,?,?,?,?,?,?,?,?)", tuple(rec.__dict__.values()))
                if job_kind:
                    now = time.time()
                    self._db.execute("INSERT INTO jobs (episode_id, kind, state, created_unix, updated_unix) VALUES (?,?,?,?,?)",
                                     (rec.episode_id, job_kind, "queued", now, now))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    # -- jobs --------------------------------------------------------------------------------------

    def jobs(self, state: str | None = None) -> list[Job]:
        if state is None:
            return [Job(*r) for r in self._rows("SELECT * FROM jobs ORDER BY job_id")]
        return [Job(*r) for r in self._rows("SELECT * FROM jobs WHERE state = ? ORDER BY job_id", (state,))]

    # For the dashboard: aggregates in SQL, so that a page view holds the lock (which the event
    # loop's lookups wait for) for milliseconds, not for a read of every job ever.

    def latest_jobs(self) -> dict[str, Job]:
        """Each episode's newest job."""
        rows = self._rows("SELECT j.* FROM jobs j JOIN (SELECT MAX(job_id) AS newest FROM jobs GROUP BY episode_id) n "
                          "ON j.job_id = n.newest")
        return {r[1]: Job(*r) for r in rows}

    def job_counts(self) -> dict[str, int]:
        return dict(self._rows("SELECT state, COUNT(*) FROM jobs GROUP BY state"))

    def episode_counts(self) -> dict[str, int]:
        return dict(self._rows("SELECT state, COUNT(*) FROM episodes GROUP BY state"))

    def job_errors(self, limit: int) -> list[Job]:
        """The newest jobs that failed or carry an error from an attempt."""
        return [Job(*r) for r in self._rows("SELECT * FROM jobs WHERE error != '' OR state = 'failed' "
                                            "ORDER BY updated_unix DESC, job_id DESC LIMIT ?", (limit,))]

    def recent_episodes(self, state: str, limit: int) -> list[EpisodeRecord]:
        return [EpisodeRecord(*r) for r in self._rows("SELECT * FROM episodes WHERE state = ? "
                                                      "ORDER BY updated_unix DESC LIMIT ?", (state, limit))]

    def claim(self, kinds: tuple[str, ...] = ("process", "remove")) -> Job | None:
        """The oldest queued job of these kinds, now running (its attempts counted), or None."""
        jobs = self._claim(kinds, 1)
        return jobs[0] if jobs else None

    def claim_all(self, kinds: tuple[str, ...] = ("process", "remove")) -> list[Job]:
        """Every queued job of these kinds, now running (attempts counted), oldest first: the batch
        that one processing run takes (`dexwild process --watch`, trainer/ingest/watch.py)."""
        return self._claim(kinds, -1)

    def _claim(self, kinds: tuple[str, ...], limit: int) -> list[Job]:
        marks = ",".join("?" * len(kinds))
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")  # one transaction: a second worker gets none of these
            try:
                ids = [r[0] for r in self._db.execute(f"SELECT job_id FROM jobs WHERE state = 'queued' AND kind IN ({marks}) "
                                                      "ORDER BY job_id LIMIT ?", (*kinds, limit)).fetchall()]
                now = time.time()
                for job_id in ids:
                    self._db.execute("UPDATE jobs SET state = 'running', attempts = attempts + 1, updated_unix = ? "
                                     "WHERE job_id = ?", (now, job_id))
                jobs = [Job(*self._db.execute("SELECT * FROM jobs WHERE job_id = ?", (i,)).fetchone()) for i in ids]
                self._db.execute("COMMIT")
                return jobs
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def finish(self, job_id: int, error: str = "") -> None:
        """Mark a running job done (no error) or failed (with the one-line error)."""
        state = "failed" if error else "done"
        with self._lock:
            self._db.execute("UPDATE jobs SET state = ?, error = ?, updated_unix = ? WHERE job_id = ? AND state = 'running'",
                             (state, error, time.time(), job_id))

    def retry(self, job_id: int, error: str) -> None:
        """A running job back to queued after a failed attempt, its reason kept (the next claim
        counts one more attempt)."""
        with self._lock:
            self._db.execute("UPDATE jobs SET state = 'queued', error = ?, updated_unix = ? WHERE job_id = ? AND state = 'running'",
                             (error, time.time(), job_id))

    def requeue_running(self) -> int:
        """Jobs left running by a worker that died go back to queued; returns how many."""
        with self._lock:
            cur = self._db.execute("UPDATE jobs SET state = 'queued', updated_unix = ? WHERE state = 'running'", (time.time(),))
            return cur.rowcount
