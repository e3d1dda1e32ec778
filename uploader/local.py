"""The uploader's dealings with this computer: reading an episode's manifest as queued, removing
verified copies when the disk is short, telling whether a recording is under way, thread priority."""
from __future__ import annotations

import logging
import os
import shutil
import threading
import time
from pathlib import Path

from contract.manifest import MAX_MANIFEST_BYTES, Manifest, ManifestError, fsync_dir
from contract.names import UnsafeName
from recorder.store import EpisodeStore
from uploader.config import UploadConfig
from uploader.queue import REMOVED, VERIFIED, QueueEntry, UploadQueue

log = logging.getLogger(__name__)

RECORDING_FRESH_S = 5.0  # the recorder writes a chunk at least every second while recording
NICE_INCREMENT = 10


def read_own_manifest(root: Path, entry: QueueEntry) -> bytes:
    """The manifest's bytes, read once (what is hashed is what is sent), checked to still describe the
    queued episode: a manifest rewritten since the scan is sent only after the next scan."""
    path = entry.manifest_path(root)
    with open(path, "rb") as f:
        raw = f.read(MAX_MANIFEST_BYTES + 1)
    if len(raw) > MAX_MANIFEST_BYTES:
        raise ManifestError(f"{path}: over {MAX_MANIFEST_BYTES // 2**20} MiB, not a manifest")
    try:
        m = Manifest.from_json(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ManifestError(f"{path}: not UTF-8 text") from None
    if (m.episode_id, m.sha256, m.file) != (entry.episode_id, entry.sha256, entry.mcap_name):
        raise ManifestError(f"{path}: changed since it was queued")
    return raw


def manifest_size(root: Path, entry: QueueEntry) -> int:
    try:
        return entry.manifest_path(root).stat().st_size
    except (OSError, UnsafeName):
        return 0


def recording_now(root: Path) -> bool:
    """An episode is being written: a `.mcap.partial` changed in the last seconds. A crash's leftover
    partial does not change, so it does not hold uploads back for ever."""
    now = time.time()
    for p in EpisodeStore(root).partials():
        try:
            if now - p.stat().st_mtime < RECORDING_FRESH_S:
                return True
        except OSError:
            continue  # finished and renamed meanwhile
    return False


def free_gib(root: Path) -> float:
    return shutil.disk_usage(root).free / 2**30


def remove_verified_copies(root: Path, queue: UploadQueue, config: UploadConfig) -> list[str]:
    """While free space is under min_free_gib: remove the oldest verified episodes older than the
    retention (MCAP first, then the manifest); never anything else. The ids removed."""
    removed: list[str] = []
    if free_gib(root) >= config.min_free_gib:
        return removed
    cutoff = time.time() - config.retention_days * 86400
    # REMOVED rows whose files are still there: a crash between the state change and the unlinks.
    candidates = sorted((e for e in queue.entries(VERIFIED, REMOVED) if e.verified_unix and e.verified_unix <= cutoff
                         and not e.in_trash), key=lambda e: (e.state == VERIFIED, e.verified_unix))
    for entry in candidates:
        if free_gib(root) >= config.min_free_gib:
            break
        try:
            mcap, manifest = entry.mcap_path(root), entry.manifest_path(root)
            if entry.state == REMOVED and not mcap.exists() and not manifest.exists():
                continue
            if manifest.exists() or entry.state == VERIFIED:
                read_own_manifest(root, entry)  # still the very episode the server verified
            if mcap.exists() or entry.state == VERIFIED:
                if mcap.stat().st_size != entry.bytes:
                    raise ManifestError(f"{mcap}: size differs from the verified one")
        except (OSError, UnsafeName, ManifestError) as e:
            log.warning("not removing %s: %s", entry.episode_id, e)
            continue
        # The state first: a crash after it leaves files the next pass removes, never a queue that
        # believes it still has an episode it has not (it would look unsent).
        if entry.state != REMOVED:
            queue.update(entry.episode_id, state=REMOVED)
        for path in (mcap, manifest):
            path.unlink(missing_ok=True)
        fsync_dir(mcap.parent)
        removed.append(entry.episode_id)
        log.info("removed the local copy of %s (verified, retention passed, disk short)", entry.episode_id)
    return removed


def lower_priority() -> None:
    """Lower the calling thread's CPU and I/O priority (Linux: per thread, by its task id)."""
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + NICE_INCREMENT))
    except (AttributeError, OSError) as e:
        log.info("could not lower the uploader's CPU priority: %s", e)
    try:
        import psutil

        psutil.Process(tid).ionice(psutil.IOPRIO_CLASS_IDLE)
    except Exception as e:  # not Linux, or psutil missing: uploads still work, only less politely
        log.info("could not lower the uploader's I/O priority: %s", e)
