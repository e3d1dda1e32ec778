"""Episodes from uploads: verification on completion, the raw store, states and jobs.

An episode is two uploads with one episode_id: its manifest (role `manifest`) and its MCAP (role
`mcap`). When both are complete, `settle()` verifies them and moves the pair into the raw store with
`RawStore.add`, exactly as `dexwild store import` does, then records `stored` and queues a `process`
job in one transaction. Order matters for crashes: files into the store (durable), then the database
row and job, then the uploads are removed; `recover()` at start redoes whatever a crash cut short.

Every method here does file I/O and runs in a worker thread, one call per episode at a time (the
server holds a per-episode lock around it).
"""
from __future__ import annotations

import hashlib
import logging
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from contract.manifest import Manifest, ManifestError, manifest_path, read_manifest
from trainer.ingest.jobs import EpisodeRecord, IngestDB
from trainer.ingest.uploads import DISK_FULL, Upload, UploadInfo, UploadTable
from trainer.store import RawStore, StoreError

log = logging.getLogger(__name__)


class Rejected(Exception):
    """The uploads of an episode do not make a valid episode; str() is the reason the client sees."""


@dataclass(frozen=True)
class Outcome:
    state: str  # stored | pending | rejected
    reason: str = ""
    conflict: bool = False  # a different file under an episode id already stored (the client gets 409)
    disk_full: bool = False  # storing failed for lack of space (507; the client retries later)
    sha256: str = ""  # with `stored`: the stored MCAP's, told to the client with the answer


class EpisodeBook:
    def __init__(self, store_root: Path, uploads: UploadTable, db: IngestDB) -> None:
        self.root = Path(store_root)
        self.store = RawStore(self.root)
        self.uploads = uploads
        self.db = db

    # -- at start ----------------------------------------------------------------------------------

    def sync_from_store(self) -> int:
        """Episodes in raw/ that the database does not have as stored (put there by `store import`, or
        stored by a server killed before it wrote the row) become stored rows with a queued job, so
        none is missing from `GET /episodes` or from processing. Returns how many were added."""
        added = 0
        for ep in self.store.episodes():
            rec = self.db.episode(ep.episode_id)
            if rec is not None and rec.state == "stored":
                continue
            self.db.set_episode(self._record(ep.manifest, ep.path, "", "", "found in the raw store"), job_kind="process")
            added += 1
        return added

    def recover(self) -> list[tuple[str, Outcome]]:
        """Settle every episode that has complete uploads (a crash between receiving and storing)."""
        episodes = sorted({u.info.episode_id for u in self.uploads.all() if u.complete})
        return [(e, self.settle(e)) for e in episodes]

    # -- the states --------------------------------------------------------------------------------

    def status(self, episode_id: str) -> dict[str, Any] | None:
        """What `GET /episodes/<id>` answers; None: not known (404)."""
        rec = self.db.episode(episode_id)
        if rec is not None and rec.state == "stored":
            return self._answer(episode_id, "stored", rec.sha256, rec.bytes, "")
        uploads = self.uploads.of_episode(episode_id)
        if uploads:
            parts = [f"{u.info.role} {u.durable_offset}/{u.info.length} bytes" for u in uploads]
            mcap = [u for u in uploads if u.info.role == "mcap"]
            sha, size = (mcap[-1].info.sha256, mcap[-1].info.length) if mcap else ("", 0)
            return self._answer(episode_id, "pending", sha, size, "receiving: " + ", ".join(parts))
        if rec is not None and rec.state == "rejected":
            return self._answer(episode_id, "rejected", rec.sha256, rec.bytes, rec.reason)
        return None

    def stored(self) -> list[dict[str, Any]]:
        return [r.public() for r in self.db.episodes("stored")]

    def deleted(self, episode_id: str) -> bool:
        rec = self.db.episode(episode_id)
        return rec is not None and rec.state == "deleted"

    def on_create(self, info: UploadInfo) -> Outcome | None:
        """Before an upload is created: None to go ahead; `stored` when this very file is stored
        already (the client skips it); a conflict when a different MCAP is stored under this id."""
        rec = self.db.episode(info.episode_id)
        if rec is None or rec.state != "stored":
            return None
        if info.role == "mcap":
            if info.sha256 == rec.sha256:
                return Outcome("stored")
            return Outcome("stored", f"episode {info.episode_id} is already stored with another file "
                                     f"(sha256 {rec.sha256[:12]}...); not replacing it", conflict=True)
        if info.sha256 == rec.manifest_sha256:
            return Outcome("stored")
        return None  # another manifest text: only its content tells whether it is the same episode

    # -- completion --------------------------------------------------------------------------------

    def settle(self, episode_id: str) -> Outcome:
        """Called when an upload of `episode_id` completes: verify and store once both are there."""
        uploads = [u for u in self.uploads.of_episode(episode_id) if u.complete]
        rec = self.db.episode(episode_id)
        if rec is not None and rec.state == "stored":
            return self._duplicates(rec, uploads)
        newest = {u.info.role: u for u in uploads}  # of_episode sorts by creation: the last one wins
        if "manifest" not in newest or "mcap" not in newest:
            missing = "manifest" if "manifest" not in newest else "mcap"
            return Outcome("pending", f"waiting for the {missing}")
        man_u, mcap_u = newest["manifest"], newest["mcap"]
        try:
            manifest, sha = self._verify(episode_id, man_u, mcap_u)
            dest, new = self.store.add(mcap_u.data_path, manifest, move=True, known_sha256=sha)
        except (Rejected, StoreError) as e:
            return self._reject(episode_id, [man_u, mcap_u], str(e), conflict=isinstance(e, StoreError))
        except OSError as e:
            full = e.errno in DISK_FULL
            reason = f"the server could not store it ({e.strerror or e}); send it again later"
            return replace(self._reject(episode_id, [man_u, mcap_u], reason), disk_full=full)
        rec = self._record(manifest, dest, man_u.info.sha256, mcap_u.info.device, "")
        self.db.set_episode(rec, job_kind="process" if new else None)
        for u in (man_u, mcap_u):
            self.uploads.remove(u, durable=False)  # stored and recorded: a crash here only leaves duplicates
        self._duplicates(rec, [u for u in uploads if u not in (man_u, mcap_u)])  # older complete copies
        log.info("stored %s (%d bytes, from %s)%s", episode_id, manifest.bytes, mcap_u.info.device,
                 "" if new else ", already in the raw store")
        return Outcome("stored", sha256=manifest.sha256)

    def _verify(self, episode_id: str, man_u: Upload, mcap_u: Upload) -> tuple[Manifest, str]:
        raw = man_u.data_path.read_bytes()  # at most MAX_MANIFEST_BYTES: creation refuses larger
        if hashlib.sha256(raw).hexdigest() != man_u.info.sha256:
            raise Rejected("the manifest's bytes do not match its sha256 (corrupted in transit); send it again")
        try:
            manifest = Manifest.from_json(raw.decode("utf-8"))
        except (ManifestError, UnicodeDecodeError) as e:
            raise Rejected(f"the manifest is not valid: {e}") from None
        if manifest.episode_id != episode_id:
            raise Rejected(f"the manifest is for episode {manifest.episode_id!r}, not {episode_id!r}")
        if manifest.deleted:
            raise Rejected("the manifest says the episode was deleted on the device; nothing to store")
        if manifest.file != mcap_u.info.filename:
            raise Rejected(f"the manifest names file {manifest.file!r}, the upload is {mcap_u.info.filename!r}")
        if mcap_u.info.sha256 != manifest.sha256:
            raise Rejected(f"the MCAP upload's sha256 {mcap_u.info.sha256[:12]}... differs from its manifest's "
                           f"{manifest.sha256[:12]}...")
        if mcap_u.info.length != manifest.bytes:
            raise Rejected(f"the MCAP upload is {mcap_u.info.length} bytes, its manifest says {manifest.bytes}")
        sha = self.uploads.sha256(mcap_u)
        if sha != manifest.sha256:
            raise Rejected(f"the received MCAP's sha256 {sha[:12]}... does not match its manifest's "
                           f"{manifest.sha256[:12]}... (corrupted in transit); send it again")
        return manifest, sha

    def _duplicates(self, rec: EpisodeRecord, uploads: list[Upload]) -> Outcome:
        """Complete uploads of an episode already stored: accepted, compared, discarded."""
        conflict = ""
        for u in uploads:
            if u.info.role == "mcap":
                # The same file (even if damaged in transit): its declared sha256 says so, or its bytes.
                if rec.sha256 != u.info.sha256 and rec.sha256 != self.uploads.sha256(u):
                    conflict = f"episode {rec.episode_id} is already stored with another file; not replacing it"
            else:
                try:
                    other = Manifest.from_json(u.data_path.read_text(encoding="utf-8")).sha256
                except (ManifestError, UnicodeDecodeError, OSError):
                    other = ""
                if other != rec.sha256:
                    conflict = f"episode {rec.episode_id} is already stored with another manifest; not replacing it"
            self.uploads.remove(u)
        return Outcome("stored", conflict, conflict=bool(conflict), sha256=rec.sha256)

    def _reject(self, episode_id: str, uploads: list[Upload], reason: str, conflict: bool = False) -> Outcome:
        mcap = [u for u in uploads if u.info.role == "mcap"]
        sha, size = (mcap[0].info.sha256, mcap[0].info.length) if mcap else ("", 0)
        device = uploads[0].info.device if uploads else ""
        self.db.set_episode(EpisodeRecord(episode_id, "rejected", sha, size, reason, "", "", "", "", "", device, time.time()))
        for u in uploads:
            self.uploads.remove(u)
        log.warning("rejected %s: %s", episode_id, reason)
        return Outcome("rejected", reason, conflict=conflict)

    # -- deletion ----------------------------------------------------------------------------------

    def delete(self, episode_id: str, device: str) -> bool | None:
        """`DELETE /episodes/<id>` from `device`: the stored episode moves to <store>/deleted/ and a
        `remove` job is queued; the device's uploads of it in progress are dropped. False when there
        was nothing to delete; None when another device stored it (only that one may delete it)."""
        rec = self.db.episode(episode_id)
        if rec is not None and rec.state in ("stored", "deleted") and rec.device != device:
            return None
        dropped = [u for u in self.uploads.of_episode(episode_id) if u.info.device == device]
        for u in dropped:
            self.uploads.remove(u)
        if rec is None or rec.state == "rejected":
            return bool(dropped)
        if rec.state == "deleted":
            return True  # idempotent: a client that lost the first answer asks again
        path = self.root / rec.path
        if path.exists():
            moved = self.store.remove_to_deleted(path, read_manifest(manifest_path(path)))
            rel = os.path.relpath(moved, self.root)
        else:  # removed by hand: the row follows the store
            rel = rec.path
        self.db.set_episode(replace(rec, state="deleted", path=rel, reason="deleted by its device",
                                    updated_unix=time.time()), job_kind="remove")
        log.info("deleted %s (moved to %s)", episode_id, rel)
        return True

    # -- helpers -----------------------------------------------------------------------------------

    def _record(self, m: Manifest, path: Path, manifest_sha: str, device: str, reason: str) -> EpisodeRecord:
        labels = [str(m.meta.get(k, "")) for k in ("collector", "location", "task")]
        rel = os.path.relpath(path, self.root)
        return EpisodeRecord(m.episode_id, "stored", m.sha256, m.bytes, reason, manifest_sha, rel, *labels, device, time.time())

    @staticmethod
    def _answer(episode_id: str, state: str, sha: str, size: int, reason: str) -> dict[str, Any]:
        return {"episode_id": episode_id, "state": state, "sha256": sha, "bytes": size, "reason": reason}

