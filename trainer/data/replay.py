"""A small ReplayBuffer-style reader over one training dataset (docs/FORMAT.md, "Training dataset").

Opening reads only the group's attributes; each array is read on first use. The per-step arrays
(poses, joints, state, valid, offsets) are small and read whole; the JPEG blobs never are: a step's
image is a slice of its chunk, memory-mapped straight from the chunk file when the array is
stored uncompressed on a local disk (as `dexwild process` writes it), read through zarr otherwise.
A buffer pickles as its path alone, so every DataLoader worker (fork or spawn) opens its own
handles, and one forked after a parent read anything drops the parent's zarr handles (its numpy
arrays and read-only maps are plain memory, shared copy-on-write).

A buffer reads one build of its dataset to the end: `dexwild process` (and its watcher) writes each
build into a folder of its own and points `<name>.zarr` at it (trainer/process/dataset_builds.py).
Opening resolves the link once and holds a shared flock on that build's lock file, which the writer
respects: it removes an old build only when nobody holds it. Workers open the same build, never a
newer one the link names by then.
"""
from __future__ import annotations

import fcntl
import functools
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import zarr

# The writer's constants (trainer/process/dataset.py FORMAT, VERSION; tests check they agree),
# repeated so that loader workers need not import the processing stack.
FORMAT = "dexwild-dataset"
VERSION = 1
STEP_ARRAYS = ("ee_pose", "hand_joints", "state", "valid")
BUILDS = ".builds"  # the writer's folder of builds (trainer/process/dataset_builds.py)
LOCK = ".lock"  # <build>.lock beside each build: readers flock it shared, the writer exclusive to remove the build


class DataError(Exception):
    """A dataset or data config that training cannot use; the message is one line saying what to do."""


def _zarr_json(folder: Path) -> dict[str, Any] | None:
    try:
        return json.loads((folder / "zarr.json").read_text())
    except (OSError, ValueError):
        return None


class _Blob:
    """Byte ranges of one `images/<camera>/data` array (uint8, 1-D)."""

    def __init__(self, folder: Path, array: Any, check: Any = lambda: None) -> None:
        self.array = array  # zarr array, the fallback (reads whole chunks)
        self.check = check  # raises when the folder is no longer the one opened
        self.maps: dict[int, np.ndarray] = {}
        self.chunk, self.keyfmt = 0, None
        meta = _zarr_json(folder)
        # Zarr v3 spec: with only the `bytes` codec a chunk file holds the chunk's raw bytes, named by
        # the chunk key encoding ("default": c<sep><index>); then a slice is a view of a mapped file.
        if (meta and meta.get("data_type") == "uint8" and [c.get("name") for c in meta.get("codecs", [])] == ["bytes"]
                and not meta.get("storage_transformers") and meta.get("chunk_key_encoding", {}).get("name") == "default"):
            sep = meta["chunk_key_encoding"].get("configuration", {}).get("separator", "/")
            self.chunk = int(meta["chunk_grid"]["configuration"]["chunk_shape"][0])
            self.keyfmt = str(folder / "c") + sep + "{}"

    def _map(self, k: int) -> np.ndarray | None:
        if k not in self.maps:
            path = self.keyfmt.format(k)  # type: ignore[union-attr]
            self.check()
            if not os.path.exists(path):  # a missing chunk is the fill value: let zarr say so
                return None
            self.maps[k] = np.memmap(path, dtype=np.uint8, mode="r")
        return self.maps[k]

    def read(self, start: int, stop: int) -> np.ndarray:
        if stop <= start:
            return np.zeros(0, np.uint8)
        if self.keyfmt is None:
            return np.asarray(self.array[start:stop])
        parts = []
        for k in range(start // self.chunk, (stop - 1) // self.chunk + 1):
            m = self._map(k)
            if m is None:
                return np.asarray(self.array[start:stop])
            lo, hi = max(start - k * self.chunk, 0), min(stop - k * self.chunk, self.chunk)
            parts.append(m[lo:hi])
        return parts[0] if len(parts) == 1 else np.concatenate(parts)  # a JPEG across two chunks: copied


class _Gone(Exception):
    """The build is gone (removed by the writer, or being removed as we looked)."""


def _hold(build: Path, whole: bool = True) -> int | None:
    """A shared flock on the build's lock file (the writer removes no build whose lock is held): the
    descriptor, or None where no lock can be had (a read-only folder without a lock file, a file
    system without flock): then the build is read unprotected. _Gone when the build is gone (or,
    `whole`, emptied by the writer before the lock was ours)."""
    lock = build.with_name(build.name + LOCK)
    try:
        fd: int | None = os.open(lock, os.O_RDONLY | os.O_CREAT | os.O_CLOEXEC, 0o644)  # creates only if missing
    except FileNotFoundError:
        raise _Gone from None
    except OSError:
        fd = None
    if fd is not None:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH)  # waits only while the writer is removing this very build
        except OSError:
            os.close(fd)
            fd = None
    if whole and not (build / "zarr.json").exists():
        if fd is not None:
            os.close(fd)
        raise _Gone
    return fd


def _ident(folder: Path) -> tuple[int, int]:
    st = os.stat(folder)
    return st.st_dev, st.st_ino


def _still_opened(path: Path, build: Path, ident: tuple[int, int]) -> None:
    """DataError unless `build` is still the folder opened (a build never moves; a plain folder from
    before builds is moved into .builds by the next rebuild, and its path then names another build)."""
    try:
        same = _ident(build) == ident
    except OSError:
        same = False
    if not same:
        raise DataError(f"{path}: the dataset folder this run opened was replaced by a rebuild while it read it; "
                        f"start the run again")


def _pin(path: Path) -> tuple[Path, int | None]:
    """The build the dataset at `path` names now, held (a link swapped meanwhile is resolved again).
    A plain folder (a copied dataset, or one from before builds) is simply itself."""
    for _ in range(10):
        build = Path(os.path.realpath(path))
        try:
            return build, _hold(build, whole=path.is_symlink())
        except _Gone:
            continue
    raise DataError(f"{path}: the dataset was replaced ten times while it was being opened; open it again")


class ReplayBuffer:
    """One dataset store: attributes, the episode index, per-step arrays and JPEG bytes per step.

    Raises DataError (one line) for a missing path or a store that is not a dexwild dataset.
    """

    def __init__(self, path: str | os.PathLike[str], build: str | os.PathLike[str] | None = None) -> None:
        """`build`: read that build of the dataset (one a caller opened before), not the current one."""
        self.path = Path(path)
        self._fd: int | None = None
        if build is not None:
            self.build = Path(build)
            self._fd = self._hold_again()
        else:
            if not self.path.exists():
                raise DataError(f"dataset not found: {self.path} (give the path of a .zarr store that `dexwild process` wrote)")
            if not self.path.is_dir():
                raise DataError(f"{self.path} is not a dexwild dataset: no zarr group there (expected a .zarr store "
                                f"that `dexwild process` wrote)")
            self.build, self._fd = _pin(self.path)  # the folder read from here on, whatever the link says later
        self._id = _ident(self.build)  # a plain folder can be moved away (replaced by a link): noticed
        self.attrs = self._read_attrs()
        self._reset()

    def _hold_again(self) -> int | None:
        try:
            return _hold(self.build)
        except _Gone:
            raise DataError(f"{self.path}: the build this run opened ({self.build.name}) is gone; start the run again") from None

    def _check(self) -> None:
        _still_opened(self.path, self.build, self._id)

    def close(self) -> None:
        """Let the writer remove this build once it is not the current one (also at exit)."""
        fd, self._fd = getattr(self, "_fd", None), None  # also for a buffer whose unpickling failed
        if fd is not None:
            os.close(fd)

    def __del__(self) -> None:
        self.close()

    # -- opening -----------------------------------------------------------------------------------
    def _read_attrs(self) -> dict[str, Any]:
        p = self.path
        meta = _zarr_json(self.build)
        if meta is None or meta.get("node_type") != "group":
            raise DataError(f"{p} is not a dexwild dataset: no zarr group there (expected a .zarr store "
                            f"that `dexwild process` wrote)")
        attrs = meta.get("attributes", {})
        if attrs.get("format") != FORMAT:
            raise DataError(f"{p} is not a dexwild dataset: its format attribute is {attrs.get('format')!r}, "
                            f"not {FORMAT!r} (give a store that `dexwild process` wrote)")
        if attrs.get("version") != VERSION:
            raise DataError(f"{p}: dataset version {attrs.get('version')!r} is not {VERSION}, the one this "
                            f"reader knows (rebuild it with `dexwild process`)")
        for key in ("embodiment", "sides", "cameras", "joint_names"):
            if key not in attrs:
                raise DataError(f"{p}: dataset attribute {key!r} is missing (rebuild it with `dexwild process`)")
        return attrs

    def _reset(self) -> None:
        self._pid = os.getpid()
        self._root: Any = None
        self._arrays: dict[str, np.ndarray] = {}
        self._blobs: dict[str, _Blob] = {}
        self._offsets: dict[str, np.ndarray] = {}

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "build": self.build, "id": self._id, "attrs": self.attrs}  # workers open their own handles

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.path, self.build, self._id, self.attrs = state["path"], state["build"], state["id"], state["attrs"]
        self._fd = self._hold_again()  # the same build as the parent's, which holds it too
        self._check()
        self._reset()

    @property
    def root(self) -> Any:
        if self._pid != os.getpid():  # forked: zarr's handles belong to the parent
            self._pid, self._root, self._blobs = os.getpid(), None, {}
        if self._root is None:
            self._check()
            self._root = zarr.open_group(str(self.build), mode="r")
        return self._root

    def _node(self, key: str) -> Any:
        try:
            return self.root[key]
        except KeyError:
            raise DataError(f"{self.path}: array {key!r} is missing (a damaged or partial store; "
                            f"rebuild it with `dexwild process`)") from None

    # -- attributes --------------------------------------------------------------------------------
    @property
    def embodiment(self) -> str:
        return str(self.attrs["embodiment"])

    @property
    def sides(self) -> list[str]:
        return list(self.attrs["sides"])

    @property
    def cameras(self) -> list[str]:
        return list(self.attrs["cameras"])

    @property
    def n_joints(self) -> int:
        return len(self.attrs["joint_names"])

    @property
    def action_dim(self) -> int:
        """Width of one action step: per hand 9 (relative EE pose) + the hand's joint targets."""
        return len(self.sides) * (9 + self.n_joints)

    @property
    def state_dim(self) -> int:
        return int(self.array("state").shape[1])

    @property
    def image_size(self) -> int:
        return int(self.attrs.get("image_size", 224))

    # -- steps and episodes ------------------------------------------------------------------------
    def array(self, name: str) -> np.ndarray:
        """`data/<name>`, read whole on first use (the per-step arrays are small)."""
        if name not in self._arrays:
            self._arrays[name] = np.asarray(self._node(f"data/{name}")[:])
        return self._arrays[name]

    @property
    def episode_ends(self) -> np.ndarray:
        if "_ends" not in self._arrays:
            self._arrays["_ends"] = np.asarray(self._node("meta/episode_ends")[:], np.int64)
        return self._arrays["_ends"]

    @property
    def n_steps(self) -> int:
        ends = self.episode_ends
        return int(ends[-1]) if len(ends) else 0

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    def episode_bounds(self, episode: int) -> tuple[int, int]:
        """[start, end) steps of an episode."""
        ends = self.episode_ends
        return (int(ends[episode - 1]) if episode else 0), int(ends[episode])

    def episode_of(self, steps: np.ndarray | int) -> np.ndarray:
        """Episode index of each step."""
        return np.searchsorted(self.episode_ends, steps, side="right")

    # -- images ------------------------------------------------------------------------------------
    def image_array(self, camera: str, index: int) -> np.ndarray:
        """Step `index`'s JPEG as a uint8 array (a view of the mapped chunk where possible)."""
        if self._pid != os.getpid():
            self.root  # noqa: B018  (drops the parent's handles)
        if camera not in self._blobs:
            if camera not in self.cameras:
                raise DataError(f"{self.path}: no camera {camera!r} (it has {', '.join(self.cameras)})")
            self._blobs[camera] = _Blob(self.build / "images" / camera / "data", self._node(f"images/{camera}/data"),
                                        functools.partial(_still_opened, self.path, self.build, self._id))
            if camera not in self._offsets:
                self._offsets[camera] = np.asarray(self._node(f"images/{camera}/offsets")[:], np.int64)
        off = self._offsets[camera]
        return self._blobs[camera].read(int(off[index]), int(off[index + 1]))

    def image(self, camera: str, index: int) -> bytes:
        """Step `index`'s JPEG bytes (empty for a step without a frame)."""
        return self.image_array(camera, index).tobytes()
