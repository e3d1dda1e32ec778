"""The JSON manifest beside each episode file, written atomically after the file is closed."""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

STATUS_COMPLETE = "complete"
STATUS_RECOVERED = "recovered"


@dataclass
class Manifest:
    episode_id: str
    file: str  # the episode file's name, beside the manifest
    sha256: str
    bytes: int
    status: str  # complete | recovered
    duration_s: float
    start_unix_ns: int
    end_unix_ns: int
    topics: dict[str, dict[str, Any]]  # topic -> count, mean_rate_hz, max_gap_ms, drops
    meta: dict[str, Any]  # the episode metadata record (EpisodeMeta fields)
    deleted: bool = False
    stop_reason: str = ""  # why recording ended when it was not the user ("disk low", "recovered after crash")
    format_version: str = "1"
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def drops(self) -> int:
        return sum(int(t.get("drops", 0)) for t in self.topics.values())

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Manifest:
        data = json.loads(text)
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in data.items() if k in known})


def sha256_file(path: Path) -> str:
    """The checksum the manifest's `sha256` holds, computed from the file on disk."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def manifest_path(episode_file: Path) -> Path:
    """`<id>.mcap` -> `<id>.json`."""
    return episode_file.with_name(episode_file.name.split(".mcap")[0] + ".json")


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, text: str) -> None:
    """Write via a temporary file, fsync, rename, fsync the folder: readers see old or new, never half."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def write_manifest(path: Path, manifest: Manifest) -> None:
    write_atomic(path, manifest.to_json())


def read_manifest(path: Path) -> Manifest:
    return Manifest.from_json(Path(path).read_text())


def make_manifest(
    episode_file: Path,
    meta: dict[str, Any],
    topics: dict[str, dict[str, Any]],
    sha256: str,
    size: int,
    status: str,
    start_unix_ns: int,
    end_unix_ns: int,
    stop_reason: str = "",
) -> Manifest:
    return Manifest(
        episode_id=meta["episode_id"],
        file=episode_file.name,
        sha256=sha256,
        bytes=size,
        status=status,
        duration_s=round((end_unix_ns - start_unix_ns) / 1e9, 6),
        start_unix_ns=start_unix_ns,
        end_unix_ns=end_unix_ns,
        topics=topics,
        meta=meta,
        stop_reason=stop_reason,
    )
