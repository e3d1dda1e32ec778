"""The upload table on disk: per upload a data file and a small JSON info file under <store>/uploads/.

The offset the server reports is the bytes durably in the data file, and nothing else: a chunk is
written, fsynced and only then counted. The info file is written once, atomically, at creation; the
offset is never stored beside the data (a second record of it could disagree with the file after a
crash: the defect that made tuspyserver store a longer, wrong file after a restart). A chunk that
carries a checksum is announced in a small `.pending` file (its start offset) before its first byte
is written, so that a server killed mid-chunk cuts the unverified bytes off when it starts again.
"""
from __future__ import annotations

import base64
import binascii
import errno
import hashlib
import json
import os
import re
import secrets
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from contract.manifest import fsync_dir, sha256_file, write_atomic
from contract.names import UnsafeName, check_label, check_name
from trainer.ingest.hashing import HashWorker

UPLOADS = "uploads"
ROLES = ("manifest", "mcap")
REQUIRED_KEYS = ("episode_id", "role", "sha256", "filename")
LABEL_KEYS = ("collector", "location", "task")
UPLOAD_ID = re.compile(r"[0-9a-f]{32}")
_HEX64 = re.compile(r"[0-9a-f]{64}")
_META_KEY = re.compile(r"[A-Za-z0-9_.-]{1,64}")
MAX_METADATA_CHARS = 16 * 1024
# What a full disk, a quota or a file-size limit makes a write raise: the client is told 507, retry later.
DISK_FULL = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})
_IOV_MAX = 512  # pieces per writev (Linux allows 1024)


class BadUpload(ValueError):
    """The request cannot create or continue an upload; str() is the one-line reason for the client."""


def parse_metadata(header: str | None) -> dict[str, str]:
    """tus `Upload-Metadata`: comma-separated `key base64(value)` pairs (a key alone means empty)."""
    if not header:
        raise BadUpload("Upload-Metadata is missing (needs episode_id, role, sha256, filename)")
    if len(header) > MAX_METADATA_CHARS:
        raise BadUpload(f"Upload-Metadata is over {MAX_METADATA_CHARS} characters")
    out: dict[str, str] = {}
    for pair in header.split(","):
        parts = pair.strip().split(" ")
        key = parts[0]
        if not _META_KEY.fullmatch(key) or len(parts) > 2:
            raise BadUpload(f"Upload-Metadata: {pair.strip()[:40]!r} is not 'key base64value'")
        if key in out:
            raise BadUpload(f"Upload-Metadata: key {key!r} is given twice")
        try:
            out[key] = base64.b64decode(parts[1], validate=True).decode("utf-8") if len(parts) == 2 else ""
        except (binascii.Error, UnicodeDecodeError):
            raise BadUpload(f"Upload-Metadata: the value of {key!r} is not base64 of UTF-8 text") from None
    return out


@dataclass(frozen=True)
class UploadInfo:
    """What the info file holds: fixed at creation."""

    upload_id: str
    length: int
    episode_id: str
    role: str  # manifest | mcap
    sha256: str  # of this file, as the client says
    filename: str
    device: str  # which token created it
    created_unix: float
    labels: dict[str, str] = field(default_factory=dict)  # collector, location, task (informational)
    metadata_header: str = ""  # echoed by HEAD, as tus asks

    @classmethod
    def from_request(cls, upload_id: str, length: int, header: str, device: str) -> UploadInfo:
        """Checked with the rules of `store import` (contract.names): a bad field is a BadUpload."""
        meta = parse_metadata(header)
        missing = [k for k in REQUIRED_KEYS if not meta.get(k)]
        if missing:
            raise BadUpload(f"Upload-Metadata lacks {', '.join(missing)}")
        role = meta["role"]
        if role not in ROLES:
            raise BadUpload(f"Upload-Metadata: role {role[:20]!r} is not one of {', '.join(ROLES)}")
        if not _HEX64.fullmatch(meta["sha256"]):
            raise BadUpload("Upload-Metadata: sha256 must be 64 lowercase hex digits")
        try:
            episode_id = check_name(meta["episode_id"], "episode_id")
            filename = check_name(meta["filename"], "filename")
            labels = {k: check_label(meta[k], k) for k in LABEL_KEYS if k in meta}
        except UnsafeName as e:
            raise BadUpload(f"Upload-Metadata: {e}") from None
        suffix = ".mcap" if role == "mcap" else ".json"
        if not filename.endswith(suffix):
            raise BadUpload(f"Upload-Metadata: a {role} file must be named *{suffix}, got {filename!r}")
        return cls(upload_id, length, episode_id, role, meta["sha256"], filename, device, time.time(), labels, header)


class Upload:
    """One upload: its info, files and the in-memory state of the process serving it."""

    def __init__(self, info: UploadInfo, folder: Path) -> None:
        self.info = info
        self.data_path = folder / f"{info.upload_id}.bin"
        self.info_path = folder / f"{info.upload_id}.json"
        self.pending_path = folder / f"{info.upload_id}.pending"
        self.durable_offset = 0  # bytes fsynced in the data file: the only offset ever reported
        # Bytes handed in order, from byte 0, to the table's hash worker (which then knows the file's
        # sha256); None when it cannot (after a restart, or a cut the worker could not follow):
        # completion then reads the file back. Only an MCAP's is asked for: a manifest is read whole.
        self.hashed: int | None = 0 if info.role == "mcap" else None
        self.write_lock: Any = None  # an asyncio.Lock, made by the server on first use
        self.stop_requested: Any = None  # an asyncio.Event: a newer PATCH wants this upload
        self.removed = False

    @property
    def complete(self) -> bool:
        return self.durable_offset == self.info.length

    def last_write_unix(self) -> float:
        """The data file's mtime: set at creation, moved by every write, kept across restarts for free."""
        try:
            return self.data_path.stat().st_mtime
        except OSError:
            return self.info.created_unix

    def expires_unix(self, expiry_days: float) -> float:
        return self.last_write_unix() + expiry_days * 86400.0


class ChunkWriter:
    """Writes one PATCH body into an upload's data file. Runs its I/O in a worker thread, one call at
    a time (the server's per-upload lock sees to that). Bytes count only after `commit()`. What is
    written is handed to the hash worker as it goes (the upload's sha256, for completion); a chunk's
    own checksum, when the client sends one, is computed here."""

    def __init__(self, upload: Upload, checksum: tuple[str, bytes] | None, hashes: HashWorker) -> None:
        self.upload = upload
        self.hashes = hashes
        self.start = upload.durable_offset
        self.pos = self.start
        self.checksum = checksum
        self._chunk_hash = hashlib.new(checksum[0]) if checksum else None
        if upload.hashed is not None and upload.hashed != upload.durable_offset:
            # An earlier writer fed bytes and ended neither committed nor cut back (it never got to
            # its end): what the worker hashed may not be what the file will hold.
            self._forget_hash()
        if checksum:  # announced durably before the first unverified byte lands (see module doc)
            write_atomic(upload.pending_path, str(self.start))
        self.failed: OSError | None = None
        self._fd = os.open(upload.data_path, os.O_WRONLY | os.O_CLOEXEC)
        os.lseek(self._fd, self.start, os.SEEK_SET)

    def write(self, pieces: list[bytes]) -> None:
        """Append the pieces as they came off the socket (one writev: no copy on the event loop)."""
        total = sum(len(p) for p in pieces)
        try:
            done = os.writev(self._fd, pieces) if len(pieces) <= _IOV_MAX else 0
            if done < total:  # rare (a full disk, a size limit: the next call raises) or many tiny pieces
                view = memoryview(b"".join(pieces))[done:]
                while view:
                    view = view[os.write(self._fd, view):]
        except OSError as e:
            self.failed = e  # the file may hold part of these bytes: only a rollback may follow
            raise
        start, self.pos = self.pos, self.pos + total
        up = self.upload
        if up.hashed == start:
            up.hashed = self.pos if self.hashes.feed(up.info.upload_id, up.data_path, start, total) else None
        if self._chunk_hash is not None:
            for p in pieces:
                self._chunk_hash.update(p)

    def checksum_matches(self) -> bool:
        return self.checksum is None or self._chunk_hash.digest() == self.checksum[1]  # type: ignore[union-attr]

    def commit(self) -> None:
        """fsync, then count the bytes: from here on HEAD reports them."""
        os.fsync(self._fd)
        self.upload.durable_offset = self.pos
        if self.upload.hashed == self.pos:
            self.hashes.snapshot(self.upload.info.upload_id)
        self._clear_pending()

    def rollback(self, to_chunk_start: bool = False) -> None:
        """Cut the data file back to the last committed byte (or to where this chunk began)."""
        up = self.upload
        if to_chunk_start and up.durable_offset != self.start:
            up.durable_offset = self.start
            self._forget_hash()  # the worker's restore point is past this chunk's start
        keep = up.durable_offset
        if up.hashed is not None and up.hashed != keep:  # back to the last commit, where it snapshotted
            up.hashed = keep if self.hashes.restore(up.info.upload_id) else None
        os.ftruncate(self._fd, keep)
        os.fsync(self._fd)
        self.pos = keep
        self._clear_pending()

    def _forget_hash(self) -> None:
        self.upload.hashed = None
        self.hashes.forget(self.upload.info.upload_id)

    def close(self) -> None:
        os.close(self._fd)

    def _clear_pending(self) -> None:
        if self.checksum:
            self.upload.pending_path.unlink(missing_ok=True)


class UploadTable:
    """All uploads of one store, loaded from <store>/uploads/ at start, and the process that hashes
    their data files (close() stops it). Thread-safe."""

    def __init__(self, store: Path) -> None:
        self.folder = Path(store) / UPLOADS
        self.folder.mkdir(parents=True, exist_ok=True)
        self.hashes = HashWorker()
        self.read_back = 0  # completions whose sha256 had to be read back from the file
        self._lock = threading.Lock()
        self._uploads: dict[str, Upload] = {}
        self.problems: list[str] = []  # what loading found and removed, "file: why"
        self._load()

    def _load(self) -> None:
        for leftover in self.folder.glob("*.tmp"):  # an info file whose atomic write was cut short
            leftover.unlink(missing_ok=True)
        for info_path in sorted(self.folder.glob("*.json")):
            try:
                upload = self._load_one(info_path)
            except (OSError, ValueError, TypeError, KeyError) as e:
                self.problems.append(f"{info_path.name}: {e}; removed")
                self._remove_files(info_path.stem)
                continue
            self._uploads[upload.info.upload_id] = upload
        known = set(self._uploads)
        for path in self.folder.iterdir():  # data or pending files without an info file: never created fully
            if path.suffix in (".bin", ".pending") and path.stem not in known:
                path.unlink(missing_ok=True)

    def _load_one(self, info_path: Path) -> Upload:
        data = json.loads(info_path.read_text(encoding="utf-8"))
        info = UploadInfo(**data)
        if info.upload_id != info_path.stem or not UPLOAD_ID.fullmatch(info.upload_id):
            raise ValueError("upload id does not match its file name")
        upload = Upload(info, self.folder)
        fd = os.open(upload.data_path, os.O_RDWR | os.O_CLOEXEC)
        try:
            if upload.pending_path.exists():  # killed mid-checksum-chunk: those bytes were never verified
                keep = int(upload.pending_path.read_text().strip())
                os.ftruncate(fd, min(keep, os.fstat(fd).st_size))
            size = os.fstat(fd).st_size
            if size > info.length:
                raise ValueError(f"data file has {size} bytes, more than the upload's {info.length}")
            os.fsync(fd)  # what the previous process wrote in order is a correct prefix: make it durable
        finally:
            os.close(fd)
        upload.pending_path.unlink(missing_ok=True)
        upload.durable_offset = size
        if size:
            upload.hashed = None  # the previous process's hash went with it
        return upload

    def create(self, info: UploadInfo) -> Upload:
        upload = Upload(info, self.folder)
        fd = os.open(upload.data_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o640)
        os.close(fd)
        write_atomic(upload.info_path, json.dumps(asdict(info), indent=1))  # fsyncs the folder too
        with self._lock:
            self._uploads[info.upload_id] = upload
        return upload

    def sha256(self, upload: Upload) -> str:
        """The sha256 (hex) of a complete upload's data file: the hash worker's, else read back."""
        if upload.hashed == upload.info.length:
            digest = self.hashes.digest(upload.info.upload_id, upload.info.length)
            upload.hashed = None  # the worker forgets a key once asked
            if digest is not None:
                return digest
        self.read_back += 1
        return sha256_file(upload.data_path)

    def close(self) -> None:
        self.hashes.close()

    def get(self, upload_id: str) -> Upload | None:
        with self._lock:
            return self._uploads.get(upload_id)

    def of_episode(self, episode_id: str) -> list[Upload]:
        with self._lock:
            return sorted((u for u in self._uploads.values() if u.info.episode_id == episode_id),
                          key=lambda u: u.info.created_unix)

    def all(self) -> list[Upload]:
        with self._lock:
            return list(self._uploads.values())

    def remove(self, upload: Upload, durable: bool = True) -> None:
        """`durable=False` when a removal undone by a crash is harmless (an upload whose episode is
        stored: the next start settles it as a duplicate and removes it), to spare an fsync."""
        with self._lock:
            self._uploads.pop(upload.info.upload_id, None)
        upload.removed = True
        self.hashes.forget(upload.info.upload_id)
        self._remove_files(upload.info.upload_id, durable)

    def _remove_files(self, upload_id: str, durable: bool = True) -> None:
        # The info file goes last, so a crash half-way leaves files that the next start removes.
        for suffix in (".bin", ".pending", ".json"):
            (self.folder / f"{upload_id}{suffix}").unlink(missing_ok=True)
        if durable:
            fsync_dir(self.folder)

    def expired(self, expiry_days: float, now: float | None = None) -> list[Upload]:
        now = time.time() if now is None else now
        return [u for u in self.all() if u.expires_unix(expiry_days) < now]

    @staticmethod
    def new_id() -> str:
        return secrets.token_hex(16)
