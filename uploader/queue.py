"""The durable upload queue: one SQLite file in the data root, `<data_root>/upload-queue.sqlite`.

Per episode it keeps where the files are (session folder and file names, never a full path from a
manifest), the sha256 and size from the manifest, the state, the tus upload URL of each file (so a
restarted uploader resumes instead of starting again), the bytes the server confirmed, the attempts
and the last error in plain words.

WAL with synchronous=FULL: every commit is on disk before the worker acts on it. The order that
matters is "verified" committed before a local copy is removed; with NORMAL a power cut could undo
that commit while the unlink survived, leaving a queue that believes an episode it no longer has is
unsent. The cost is one fsync per state change or chunk (chunk_mib), nothing beside the recorder's writes.

States: queued -> uploading -> verifying -> verified [-> removed_local]; failed (needs a person or
retry_now); trashed (deleted before anything was sent: never sent); delete_queued -> deleted_sent
(deleted after something was sent: the server is told).
"""
from __future__ import annotations

import sqlite3
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

from contract.names import UnsafeName, check_name, inside
from recorder.store import TRASH, EpisodeStore, StoredEpisode

__all__ = ["QUEUE_FILE", "STATES", "QueueEntry", "QueueError", "ScanReport", "UploadQueue"]

QUEUE_FILE = "upload-queue.sqlite"
SCHEMA_VERSION = 1

QUEUED, UPLOADING, VERIFYING, VERIFIED, FAILED = "queued", "uploading", "verifying", "verified", "failed"
TRASHED, DELETE_QUEUED, DELETED_SENT, REMOVED = "trashed", "delete_queued", "deleted_sent", "removed_local"
STATES = (QUEUED, UPLOADING, VERIFYING, VERIFIED, FAILED, TRASHED, DELETE_QUEUED, DELETED_SENT, REMOVED)
SENT_SOMETHING = (UPLOADING, VERIFYING, VERIFIED, REMOVED)  # the server may hold (part of) it

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS episodes (
  episode_id TEXT PRIMARY KEY,
  session TEXT NOT NULL,
  mcap_name TEXT NOT NULL,
  manifest_name TEXT NOT NULL,
  in_trash INTEGER NOT NULL DEFAULT 0,
  sha256 TEXT NOT NULL,
  bytes INTEGER NOT NULL,
  collector TEXT NOT NULL DEFAULT '',
  location TEXT NOT NULL DEFAULT '',
  task TEXT NOT NULL DEFAULT '',
  start_unix_ns INTEGER NOT NULL DEFAULT 0,
  state TEXT NOT NULL CHECK (state IN ({", ".join(repr(s) for s in STATES)})),
  manifest_url TEXT,
  mcap_url TEXT,
  bytes_confirmed INTEGER NOT NULL DEFAULT 0,
  attempts INTEGER NOT NULL DEFAULT 0,
  rejections INTEGER NOT NULL DEFAULT 0,
  last_error TEXT NOT NULL DEFAULT '',
  next_attempt_unix REAL NOT NULL DEFAULT 0,
  added_unix REAL NOT NULL,
  verified_unix REAL,
  updated_unix REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS episodes_by_state ON episodes (state, start_unix_ns);
"""


class QueueError(RuntimeError):
    """The queue file cannot be used; str() says what to do, in one line."""


@dataclass(frozen=True)
class QueueEntry:
    episode_id: str
    session: str
    mcap_name: str
    manifest_name: str
    in_trash: int
    sha256: str
    bytes: int
    collector: str
    location: str
    task: str
    start_unix_ns: int
    state: str
    manifest_url: str | None
    mcap_url: str | None
    bytes_confirmed: int
    attempts: int
    rejections: int
    last_error: str
    next_attempt_unix: float
    added_unix: float
    verified_unix: float | None
    updated_unix: float

    def _folder(self, root: Path) -> list[str]:
        return [TRASH, self.session] if self.in_trash else [self.session]

    def mcap_path(self, root: Path) -> Path:
        """Built from names checked when they entered the queue, and checked again to stay in `root`."""
        return inside(root, *self._folder(root), check_name(self.mcap_name, "episode file"))

    def manifest_path(self, root: Path) -> Path:
        return inside(root, *self._folder(root), check_name(self.manifest_name, "manifest file"))


@dataclass
class ScanReport:
    added: list[str] = field(default_factory=list)
    trashed: list[str] = field(default_factory=list)  # trashed before anything was sent: never sent
    deletions: list[str] = field(default_factory=list)  # trashed after: a deletion is queued
    restored: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)  # "what: why", one line each


_COLUMNS = [f.name for f in fields(QueueEntry)]


class UploadQueue:
    """The queue of one data root. Thread-safe (one connection behind a lock: the worker writes, the
    GUI reads snapshots)."""

    def __init__(self, data_root: Path) -> None:
        self.root = Path(data_root)
        self.path = self.root / QUEUE_FILE
        self._lock = threading.Lock()
        try:
            self._db = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
            row = self._db.execute("SELECT value FROM meta WHERE key = 'schema'").fetchone()
            if row is None:
                self._db.execute("INSERT INTO meta VALUES ('schema', ?)", (str(SCHEMA_VERSION),))
            elif row[0] != str(SCHEMA_VERSION):
                raise QueueError(f"upload queue {self.path} has schema {row[0]}, this program knows {SCHEMA_VERSION}: "
                                 "use the program that wrote it, or move the file aside (a new scan rebuilds it)")
        except sqlite3.DatabaseError as e:
            raise QueueError(f"upload queue {self.path} cannot be used ({e}); move it aside and start again: "
                             "a new scan rebuilds it, and episodes already stored are only checked, not re-sent") from None

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # -- reading -----------------------------------------------------------------------------------

    def _rows(self, where: str = "", args: tuple = ()) -> list[QueueEntry]:
        with self._lock:
            cur = self._db.execute(f"SELECT {', '.join(_COLUMNS)} FROM episodes {where}", args)
            return [QueueEntry(*r) for r in cur.fetchall()]

    def get(self, episode_id: str) -> QueueEntry | None:
        rows = self._rows("WHERE episode_id = ?", (episode_id,))
        return rows[0] if rows else None

    def entries(self, *states: str) -> list[QueueEntry]:
        """Rows in `states` (all when none given), in recording order."""
        if states:
            marks = ", ".join("?" * len(states))
            return self._rows(f"WHERE state IN ({marks}) ORDER BY start_unix_ns, episode_id", states)
        return self._rows("ORDER BY start_unix_ns, episode_id")

    def next_upload(self, now: float | None = None) -> QueueEntry | None:
        """The episode to send next: one already under way first (resume), then the oldest queued."""
        now = time.time() if now is None else now
        rows = self._rows(f"WHERE state IN ('{UPLOADING}', '{QUEUED}') AND next_attempt_unix <= ? "
                          f"ORDER BY state = '{UPLOADING}' DESC, start_unix_ns, episode_id LIMIT 1", (now,))
        return rows[0] if rows else None

    def counts(self) -> dict[str, int]:
        with self._lock:
            got = dict(self._db.execute("SELECT state, COUNT(*) FROM episodes GROUP BY state").fetchall())
        return {s: got.get(s, 0) for s in STATES}

    # -- writing -----------------------------------------------------------------------------------

    def update(self, episode_id: str, **changes: object) -> None:
        unknown = set(changes) - set(_COLUMNS)
        if unknown:
            raise ValueError(f"no such queue fields: {sorted(unknown)}")
        if "state" in changes and changes["state"] not in STATES:
            raise ValueError(f"unknown state {changes['state']!r}")
        changes["updated_unix"] = time.time()
        sets = ", ".join(f"{k} = ?" for k in changes)
        with self._lock:
            self._db.execute(f"UPDATE episodes SET {sets} WHERE episode_id = ?", (*changes.values(), episode_id))

    def failed_attempt(self, episode_id: str, error: str, next_attempt_unix: float = 0.0, state: str | None = None) -> None:
        """Count an attempt that did not get through, with its plain-words reason."""
        with self._lock:
            self._db.execute(
                "UPDATE episodes SET attempts = attempts + 1, last_error = ?, next_attempt_unix = ?, "
                "state = COALESCE(?, state), updated_unix = ? WHERE episode_id = ?",
                (error, next_attempt_unix, state, time.time(), episode_id))

    def restart_from_zero(self, episode_id: str, reason: str) -> None:
        """The server rejected what it got: forget the uploads, send both files again."""
        with self._lock:
            self._db.execute(
                "UPDATE episodes SET state = ?, manifest_url = NULL, mcap_url = NULL, bytes_confirmed = 0, "
                "rejections = rejections + 1, attempts = attempts + 1, last_error = ?, next_attempt_unix = 0, "
                "updated_unix = ? WHERE episode_id = ?", (QUEUED, reason, time.time(), episode_id))

    def retry_failed(self, only_error: str | None = None) -> int:
        """Failed episodes (those failed with `only_error`, if given) back to the queue, and every
        waiting one due now (the GUI's retry button); how many failed ones went back."""
        match, args = ("", ()) if only_error is None else (" AND last_error = ?", (only_error,))
        with self._lock:
            cur = self._db.execute(
                "UPDATE episodes SET state = ?, rejections = 0, next_attempt_unix = 0, updated_unix = ? "
                f"WHERE state = ?{match}", (QUEUED, time.time(), FAILED, *args))
            self._db.execute("UPDATE episodes SET next_attempt_unix = 0 WHERE state IN (?, ?, ?, ?)",
                             (QUEUED, UPLOADING, VERIFYING, DELETE_QUEUED))
            return cur.rowcount

    # -- scanning the data root --------------------------------------------------------------------

    def scan(self) -> ScanReport:
        """Bring the queue up to date with the data root: finished episodes are added, trashed ones are
        never sent (or, when something was already sent, queued as deletions), restored ones go back.

        An episode that vanished from the data root (removed by us after upload, or by hand) keeps
        its row: only the trash says "deleted"."""
        store = EpisodeStore(self.root)
        report = ScanReport()
        entries = store.episodes(include_trash=True)
        report.problems += store.problems
        # Live ones first: a crash in the middle of a move to the trash can leave a manifest on each
        # side; the file itself moved first, and which side has it decides.
        entries.sort(key=lambda e: self._in_trash(e))
        seen: set[str] = set()
        for entry in entries:
            try:
                found = self._checked(entry)
            except UnsafeName as e:
                report.problems.append(f"{entry.manifest_file}: {e}")
                continue
            if found is None:
                continue
            if found["episode_id"] in seen:
                if not found["in_trash"]:
                    report.problems.append(f"{entry.manifest_file}: episode {found['episode_id']} is in the data "
                                           "root twice; sending the first one only")
                continue
            seen.add(found["episode_id"])
            self._apply(found, report)
        return report

    def _in_trash(self, entry: StoredEpisode) -> bool:
        return entry.manifest_file.parent.parent.name == TRASH and entry.manifest_file.parent.parent.parent == self.root

    def _checked(self, entry: StoredEpisode) -> dict | None:
        """The row fields of a manifest's episode, every name checked; None when it is not finished."""
        m = entry.manifest
        in_trash = self._in_trash(entry)
        session = check_name(entry.manifest_file.parent.name, "session folder")
        manifest_name = check_name(entry.manifest_file.name, "manifest file")
        if manifest_name != m.episode_id + ".json" or m.file != m.episode_id + ".mcap":
            raise UnsafeName(f"manifest of episode {m.episode_id!r} is named {manifest_name!r} and names the file "
                             f"{m.file!r}; expected {m.episode_id}.json and {m.episode_id}.mcap")
        folder = [TRASH, session] if in_trash else [session]
        mcap = inside(self.root, *folder, m.file)  # refuses links that lead out of the data root
        if not in_trash and not mcap.is_file():
            return None  # a manifest whose file is gone or not yet there: nothing to send
        meta = m.meta
        return dict(episode_id=m.episode_id, session=session, mcap_name=m.file, manifest_name=manifest_name,
                    in_trash=int(in_trash), sha256=m.sha256, bytes=m.bytes,
                    collector=str(meta.get("collector", "")), location=str(meta.get("location", "")),
                    task=str(meta.get("task", "")), start_unix_ns=m.start_unix_ns)

    def _apply(self, found: dict, report: ScanReport) -> None:
        eid, now = found["episode_id"], time.time()
        row = self.get(eid)
        if row is None:
            if found["in_trash"]:
                return  # trashed before we ever saw it: nothing to send, nothing to remember
            cols = list(found) + ["state", "added_unix", "updated_unix"]
            with self._lock:
                self._db.execute(f"INSERT INTO episodes ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
                                 (*found.values(), QUEUED, now, now))
            report.added.append(eid)
            return
        where = dict(session=found["session"], mcap_name=found["mcap_name"],
                     manifest_name=found["manifest_name"], in_trash=found["in_trash"])
        if found["in_trash"]:
            self._trashed(row, where, report)
        else:
            self._live(row, found, where, report)

    def _trashed(self, row: QueueEntry, where: dict, report: ScanReport) -> None:
        if row.state in (TRASHED, DELETE_QUEUED, DELETED_SENT):
            self.update(row.episode_id, **where)
        elif row.state in SENT_SOMETHING or row.manifest_url or row.mcap_url:
            self.update(row.episode_id, state=DELETE_QUEUED, last_error="", next_attempt_unix=0, **where)
            report.deletions.append(row.episode_id)
        else:  # queued or failed with nothing at the server
            self.update(row.episode_id, state=TRASHED, last_error="", **where)
            report.trashed.append(row.episode_id)

    def _live(self, row: QueueEntry, found: dict, where: dict, report: ScanReport) -> None:
        if found["sha256"] != row.sha256:
            if row.state in (VERIFIED, REMOVED, DELETED_SENT, DELETE_QUEUED):
                self.update(row.episode_id, state=FAILED, **where,
                            last_error="the local file changed after it was uploaded (sha256 differs); "
                                       "the server keeps the first one")
                return
            # Not stored anywhere yet (e.g. recovered again): send the new file from zero.
            self.update(row.episode_id, state=QUEUED, sha256=found["sha256"], bytes=found["bytes"],
                        manifest_url=None, mcap_url=None, bytes_confirmed=0, last_error="", **where)
            return
        if row.state == TRASHED or row.state == DELETED_SENT:
            self.update(row.episode_id, state=QUEUED, manifest_url=None, mcap_url=None, bytes_confirmed=0,
                        attempts=0, rejections=0, last_error="", next_attempt_unix=0, verified_unix=None, **where)
            report.restored.append(row.episode_id)
        elif row.state == DELETE_QUEUED:  # restored before the deletion went out: as it was
            self.update(row.episode_id, state=VERIFIED if row.verified_unix else QUEUED, last_error="", **where)
            report.restored.append(row.episode_id)
        elif (row.session, row.mcap_name, row.manifest_name, row.in_trash) != tuple(where.values()):
            self.update(row.episode_id, **where)
