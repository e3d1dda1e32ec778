"""Where dataset builds live, so that a rebuild never changes a dataset under a reader.

`<store>/datasets/<name>.zarr` is a symbolic link to the current build,
`<store>/datasets/.builds/<name>.<build id>.zarr`. A build is written beside the others and swapped
in by replacing the link (one rename: a reader finds the old build or the new one, never half of
either). A training run opens the build the link names and reads it to the end however often the
watcher rebuilds meanwhile (trainer/data/replay.py): each reader holds a shared flock on its build's
lock file (`<build>.lock`, beside it: a regular file, as NFS locks files only, and outside the zarr
group, which would warn about it), and an older build is removed only when an exclusive flock on it
succeeds, that is, when nobody reads it; otherwise the next build tries again. A build being
written holds its own lock, so that no prune takes it half-written. Disk use grows only while old readers live.
"""
from __future__ import annotations

import fcntl
import logging
import os
import re
import secrets
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from contract.manifest import fsync_dir

BUILDS = ".builds"  # the reader's constants too (trainer/data/replay.py; tests check they agree)
LOCK = ".lock"  # <build>.lock beside each build: readers flock it shared; removing the build takes it exclusive
WRITING = ".writing"
_BUILD_NAME = re.compile(r"(.+)\.\d{8}T\d{6}Z-[0-9a-f]{6}\.zarr(\.writing)?")  # <stem>.<build id>.zarr[.writing]
_LEGACY_ID = "00000000T000000Z-"  # a folder from before builds, moved in as the oldest build

log = logging.getLogger(__name__)


@dataclass
class NewBuild:
    """A build being written: `folder` (…<id>.zarr.writing) under an exclusive lock of its own, so
    that no prune removes it half-written, and the name `final` it gets when published."""

    folder: Path
    final: Path
    _fd: int

    def abandon(self) -> None:
        """Remove the half-written folder (a failed write: never a reader's)."""
        shutil.rmtree(self.folder, ignore_errors=True)
        lock_of(self.folder).unlink(missing_ok=True)
        self._release()

    def _release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def new_build(path: Path) -> NewBuild:
    """A fresh build folder of the dataset at `path`, locked while it is written."""
    builds = path.parent / BUILDS
    builds.mkdir(parents=True, exist_ok=True)
    build_id = f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-{secrets.token_hex(3)}"
    final = builds / f"{_stem(path)}.{build_id}.zarr"
    folder = final.with_name(final.name + WRITING)
    folder.mkdir()
    fd = os.open(lock_of(folder), os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
    except OSError:  # a file system without flock: nothing to guard against there but ourselves
        pass
    return NewBuild(folder, final, fd)


def publish(path: Path, build: NewBuild) -> None:
    """The finished build made durable, renamed to its final name and made the one `path` names;
    then the dataset's older builds that nobody reads are removed. A run that keeps a build trusts
    what it holds (dataset.py `_same_build`), so it is on disk before anything names it."""
    _fsync_tree(build.folder)
    lock_of(build.folder).rename(lock_of(build.final))  # still held: no prune takes the build meanwhile
    build.folder.rename(build.final)
    fsync_dir(build.final.parent)
    link = path.with_name(path.name + ".link")
    link.unlink(missing_ok=True)
    os.symlink(os.path.relpath(build.final, path.parent), link)
    if path.is_dir() and not path.is_symlink():  # a dataset from before builds: the oldest build now
        legacy = build.final.parent / f"{_stem(path)}.{_LEGACY_ID}{secrets.token_hex(3)}.zarr"
        if lock_of(path).exists():  # its readers' lock goes with it
            lock_of(path).rename(lock_of(legacy))
        path.rename(legacy)
    os.replace(link, path)
    fsync_dir(path.parent)
    build._release()
    prune(path)


def lock_of(build: Path) -> Path:
    """The lock file of a build (or of a plain dataset folder): beside it, as zarr lists every file
    inside a group and warns about strangers."""
    return build.with_name(build.name + LOCK)


def _stem(path: Path) -> str:
    return path.name.removesuffix(".zarr")


def _fsync_tree(folder: Path) -> None:
    for top, _, files in os.walk(folder):
        for name in files:
            fd = os.open(os.path.join(top, name), os.O_RDONLY | os.O_CLOEXEC)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(top))


def builds_of(path: Path) -> list[Path]:
    """Every build of the dataset at `path`, finished or left half-written by a killed run."""
    builds = path.parent / BUILDS
    if not builds.is_dir():
        return []
    return sorted(b for b in builds.iterdir() if (m := _BUILD_NAME.fullmatch(b.name)) and m.group(1) == _stem(path))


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
        ours = p.name.endswith(".zarr") and p.name not in keep
        left = ".zarr" in p.name and p.name.endswith((".new", ".old", WRITING, ".link"))
        if ours or left:
            if p.is_symlink() or p.is_file():
                p.unlink()
            elif p.is_dir():
                shutil.rmtree(p)
    builds = out_dir / BUILDS
    if not builds.is_dir():
        return held
    for stem in sorted({m.group(1) for b in builds.iterdir() if (m := _BUILD_NAME.fullmatch(b.name))}):
        path = out_dir / f"{stem}.zarr"
        kept = prune(path, keep_current=path.name in keep)
        if kept:
            held[path.name] = len(kept)
    for f in builds.glob(f"*{LOCK}"):  # a lock whose build is gone (a reader looked as it went)
        if not f.with_name(f.name.removesuffix(LOCK)).exists():
            f.unlink(missing_ok=True)
    if not any(builds.iterdir()):
        builds.rmdir()  # no dataset left: the store's datasets folder is empty again
    return held


def _remove_unless_read(build: Path) -> bool:
    """rmtree(build) under an exclusive flock on its lock file, then the lock file; False (left
    alone) while a reader or its writer holds it, or where no lock can be had (kept rather than
    risk a reader's build)."""
    if not build.exists():
        lock_of(build).unlink(missing_ok=True)
        return True
    try:
        fd = os.open(lock_of(build), os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as e:
        log.warning("%s: cannot open its lock file (%s); kept", build, e.strerror or e)
        return False
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        except OSError as e:
            log.warning("%s: this file system gives no flock (%s); old builds are kept", build, e.strerror or e)
            return False
        shutil.rmtree(build, ignore_errors=True)
        lock_of(build).unlink(missing_ok=True)  # a reader that opens it now finds no build and looks again
        return True
    finally:
        os.close(fd)
