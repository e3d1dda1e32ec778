"""The server-side raw store: `<store>/raw/<collector>/<location>/<task>/<episode_id>.mcap` + manifest.

The ingest server fills it from uploads; `dexwild store import <data_root>` fills it from a
recorder's data folder. Every file is verified against its manifest's sha256 before it counts.
"""
from __future__ import annotations

import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from recorder.format.manifest import Manifest, manifest_path, read_manifest, sha256_file, write_manifest

RAW = "raw"
_SAFE = re.compile(r"[^A-Za-z0-9_.-]+")


class StoreError(RuntimeError):
    """The store cannot take an episode (bad manifest, checksum mismatch, name clash)."""


def safe_name(text: str) -> str:
    """A folder name from free text ('Main Cafeteria' -> 'Main_Cafeteria'); never empty."""
    return _SAFE.sub("_", text).strip("._") or "unknown"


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


class RawStore:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def episode_dir(self, m: Manifest) -> Path:
        meta = m.meta
        return self.root / RAW / safe_name(meta.get("collector", "")) / safe_name(meta.get("location", "")) / safe_name(meta.get("task", ""))

    def episodes(self) -> list[RawEpisode]:
        out = []
        for mf in sorted((self.root / RAW).glob("*/*/*/*.json")):
            try:
                m = read_manifest(mf)
            except (ValueError, TypeError, OSError):
                continue
            out.append(RawEpisode(mf.with_name(m.file), m))
        return sorted(out, key=lambda e: (e.manifest.start_unix_ns, e.episode_id))

    def add(self, episode_file: Path, manifest: Manifest) -> tuple[Path, bool]:
        """Copy one episode in, verified; returns (stored path, newly added). Never overwrites."""
        dest_dir = self.episode_dir(manifest)
        dest = dest_dir / manifest.file
        if dest.exists():
            if sha256_file(dest) == manifest.sha256:
                return dest, False
            raise StoreError(f"{dest} exists with other contents; not overwriting it")
        dest_dir.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(dest.name + ".importing")
        shutil.copyfile(episode_file, tmp)
        got = sha256_file(tmp)
        if got != manifest.sha256:
            tmp.unlink()
            raise StoreError(f"{episode_file.name}: sha256 {got[:12]} does not match its manifest ({manifest.sha256[:12]})")
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, dest)
        write_manifest(manifest_path(dest), manifest)
        return dest, True

    def import_recorder_data(self, data_root: Path) -> ImportReport:
        """Every finished, not deleted episode of a recorder's data folder (trash and quarantine skipped)."""
        from recorder.store import EpisodeStore

        report = ImportReport()
        for entry in EpisodeStore(data_root).episodes(include_trash=False):
            try:
                _, new = self.add(entry.episode_file, entry.manifest)
            except (StoreError, OSError) as e:
                report.failed[entry.episode_file.name] = str(e)
                continue
            (report.imported if new else report.already_there).append(entry.manifest.episode_id)
        return report
