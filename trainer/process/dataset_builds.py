"""Where dataset builds live, so that a rebuild never changes a dataset under a reader.

`<store>/datasets/<name>.zarr` is a symbolic link to the current build,
`<store>/datasets/.builds/<name>.<build id>.zarr`. A build is written beside the others and swapped
in by replacing the link (one rename: a reader finds the old build or the new one, never half of
either). A training run opens the build the link names and reads it to the end however often the
watcher rebuilds meanwhile (trainer/data/replay.py): each reader holds a shared flock on its build's
folder, and an older build is removed only when an exclusive flock on it succeeds, that is, when
nobody reads it; otherwise the next build tries again. Disk use grows only while old readers live.
"""
from __future__ import annotations

import fcntl
import os
import re
import secrets
import shutil
import time
from pathlib import Path

BUILDS = ".builds"  # the reader's constant too (trainer/data/replay.py; tests check they agree)
WRITING = ".writing"


def new_build(path: Path) -> tuple[Path, Path]:
    """(folder to write the build into, the name it gets when finished) for the dataset at `path`."""
    builds = path.parent / BUILDS
    builds.mkdir(parents=True, exist_ok=True)
    build_id = f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-{secrets.token_hex(3)}"
    final = builds / f"{path.name.removesuffix('.zarr')}.{build_id}.zarr"
    return final.with_name(final.name + WRITING), final


def publish(path: Path, written: Path, final: Path) -> None:
    """The finished build `written` renamed to `final` and made the one `path` names; then the
    dataset's older builds that nobody reads are removed."""
    written.rename(final)
    link = path.with_name(path.name + ".link")
    link.unlink(missing_ok=True)
    os.symlink(os.path.relpath(final, path.parent), link)
    if path.is_dir() and not path.is_symlink():  # a dataset from before builds had folders: one rename away
        old = path.with_name(path.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        path.rename(old)
        os.replace(link, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(link, path)
    prune(path)


def builds_of(path: Path) -> list[Path]:
    """Every build of the dataset at `path`, finished or left half-written by a killed run."""
    builds = path.parent / BUILDS
    if not builds.is_dir():
        return []
    name = re.compile(re.escape(path.name.removesuffix(".zarr")) + r"\.\d{8}T\d{6}Z-[0-9a-f]{6}\.zarr(\.writing)?")
    return sorted(b for b in builds.iterdir() if name.fullmatch(b.name))


def current(path: Path) -> Path | None:
    """The build `path` links to (None: no link)."""
    return path.parent / os.readlink(path) if path.is_symlink() else None


def prune(path: Path, keep_current: bool = True) -> list[Path]:
    """Remove the dataset's builds that are not the current one (`keep_current`) and that no reader
    holds; returns those kept for their readers."""
    now = current(path) if keep_current else None
    held = []
    for b in builds_of(path):
        if now is not None and b.resolve() == now.resolve():
            continue
        if not _remove_unless_read(b):
            held.append(b)
    return held


def remove_stale(out_dir: Path, keep: set[str]) -> dict[str, int]:
    """Every dataset in `out_dir` not named in `keep` (link, legacy folder, builds nobody reads),
    side names a killed run left, and builds of datasets gone; returns, per dataset, how many old
    builds were kept for their readers."""
    held: dict[str, int] = {}
    for p in out_dir.iterdir():
        if p.name.endswith(".zarr") and p.name not in keep:
            if p.is_symlink():
                p.unlink()
            elif p.is_dir():
                shutil.rmtree(p)
        elif ".zarr" in p.name and p.name.endswith((".new", ".old", WRITING, ".link")):
            if p.is_symlink() or p.is_file():
                p.unlink()
            elif p.is_dir():
                shutil.rmtree(p)
    builds = out_dir / BUILDS
    stems = {b.name.split(".")[0] for b in builds.iterdir()} if builds.is_dir() else set()
    for stem in sorted(stems):
        path = out_dir / f"{stem}.zarr"
        kept = prune(path, keep_current=path.name in keep)
        if kept:
            held[path.name] = len(kept)
    if builds.is_dir() and not any(builds.iterdir()):
        builds.rmdir()  # no dataset left: the store's datasets folder is empty again
    return held


def _remove_unless_read(build: Path) -> bool:
    """rmtree(build) under an exclusive flock on it; False (left alone) while a reader holds it."""
    try:
        fd = os.open(build, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except FileNotFoundError:
        return True
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        shutil.rmtree(build, ignore_errors=True)
        return True
    finally:
        os.close(fd)
