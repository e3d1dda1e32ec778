"""The server-side raw store: `<store>/raw/<collector>/<location>/<task>/<episode_id>.mcap` + manifest.

The ingest server fills it from uploads; `dexwild store import <data_root>` fills it from a
recorder's data folder. Every file is verified against its manifest's sha256 before it counts.
"""
from __future__ import annotations

import dataclasses
import errno
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from contract.manifest import (Manifest, ManifestError, fsync_dir, manifest_path, read_manifest, sha256_file,
                               write_manifest)
from contract.names import UnsafeName, folder_name, inside

RAW = "raw"
DELETED = "deleted"  # episodes their device deleted after upload: out of processing, never destroyed


class StoreError(RuntimeError):
    """The store cannot take an episode (bad manifest, checksum mismatch, name clash)."""


@dataclass(frozen=True)
class RawEpisode:
    path: Path  # the .mcap
    manifest: Manifest

    @property
    def episode_id(self) -> str:
        return self.manifest.episode_id


@dataclass
class ImportReport:
    imported: list[str] = field(default_factory=list)
    already_there: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)  # episode file -> reason
    skipped: list[str] = field(default_factory=list)  # "manifest path: why it is not a valid manifest"


class RawStore:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.problems: list[str] = []  # manifests the last scan skipped, "path: reason"

    def episode_dir(self, m: Manifest) -> Path:
        """`raw/<collector>/<location>/<task>`: folder names made from the labels, checked to stay inside."""
        meta = m.meta
        labels = [str(meta.get(k, "")) for k in ("collector", "location", "task")]
        return inside(self.root / RAW, *(folder_name(label) for label in labels))

    def episodes(self) -> list[RawEpisode]:
        """Every valid manifest's episode; invalid ones are listed in `problems`, not touched."""
        out, problems = [], []
        for mf in sorted((self.root / RAW).glob("*/*/*/*.json")):
            try:
                m = read_manifest(mf)
                path = inside(mf.parent, m.file)
            except (ManifestError, UnsafeName) as e:
                problems.append(str(e))
                continue
            out.append(RawEpisode(path, m))
        self.problems = problems
        return sorted(out, key=lambda e: (e.manifest.start_unix_ns, e.episode_id))

    def add(self, episode_file: Path, manifest: Manifest, *, move: bool = False,
            known_sha256: str | None = None) -> tuple[Path, bool]:
        """Copy one episode in, verified; returns (stored path, newly added). Never overwrites.

        `move`: rename the file in instead of copying it (the ingest server's uploads live in the same
        store, so an episode is not written twice). `known_sha256`, with `move` only: the sha256 that
        the caller computed over exactly these bytes as it wrote and fsynced them; it replaces reading
        the file back (right after writing, only the page cache) and a second fsync."""
        try:
            dest_dir = self.episode_dir(manifest)
            dest = inside(dest_dir, manifest.file)
        except UnsafeName as e:
            raise StoreError(str(e)) from None
        if dest.exists():
            if sha256_file(dest) == manifest.sha256:
                return dest, False
            raise StoreError(f"{dest} exists with other contents; not overwriting it")
        dest_dir.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(dest.name + ".importing")
        moved = False
        if move:
            try:
                os.replace(episode_file, tmp)
                moved = True
            except OSError as e:
                if e.errno != errno.EXDEV:  # another file system: copy as store import does
                    raise
        if not moved:
            shutil.copyfile(episode_file, tmp)
        got = known_sha256 if moved and known_sha256 else sha256_file(tmp)
        if got != manifest.sha256:
            tmp.unlink()
            raise StoreError(f"{episode_file.name}: sha256 {got[:12]} does not match its manifest ({manifest.sha256[:12]})")
        if not (moved and known_sha256):
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        os.replace(tmp, dest)  # made durable with the folder by write_manifest's fsync of it
        write_manifest(manifest_path(dest), manifest)
        return dest, True

    def remove_to_deleted(self, episode_file: Path, manifest: Manifest) -> Path:
        """Move a stored episode (file and manifest) out of raw/ into `<store>/deleted/<same folders>`,
        where the next processing run no longer sees it; nothing is destroyed. Returns the new path."""
        raw, real = os.path.realpath(self.root / RAW), os.path.realpath(episode_file)
        if not real.startswith(raw + os.sep):
            raise StoreError(f"{episode_file} is not in the raw store {self.root / RAW}")
        dest_dir = self.root / DELETED / Path(real).parent.relative_to(raw)
        dest_dir.mkdir(parents=True, exist_ok=True)
        dest = dest_dir / episode_file.name
        if dest.exists():  # deleted before, uploaded again, deleted again: keep both
            dest = dest_dir / f"{episode_file.stem}.{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.mcap"
        # The manifest first, so the moved file always has its own beside it.
        write_manifest(manifest_path(dest), dataclasses.replace(manifest, file=dest.name))
        os.replace(episode_file, dest)
        manifest_path(episode_file).unlink(missing_ok=True)
        fsync_dir(dest_dir)
        fsync_dir(episode_file.parent)
        return dest

    def import_recorder_data(self, data_root: Path) -> ImportReport:
        """Every finished, not deleted episode of a recorder's data folder (trash and quarantine skipped)."""
        from recorder.store import EpisodeStore

        report = ImportReport()
        source = EpisodeStore(data_root)
        entries = source.episodes(include_trash=False)
        report.skipped = list(source.problems)
        for entry in entries:
            try:
                _, new = self.add(entry.episode_file, entry.manifest)
            except (StoreError, OSError) as e:
                report.failed[entry.episode_file.name] = str(e)
                continue
            (report.imported if new else report.already_there).append(entry.manifest.episode_id)
        return report
