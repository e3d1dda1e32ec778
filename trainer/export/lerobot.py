"""One dexwild training dataset (zarr, docs/FORMAT.md) -> one LeRobot dataset (codebase v3.0).

The layout LeRobot's `LeRobotDataset(repo_id, root=out)` reads (docs/TRAINING.md, "LeRobot export"):
    meta/info.json                      codebase_version, fps, features (dtype, shape, names), paths
    meta/stats.json                     per feature min/max/mean/std/count/q01..q99
    meta/tasks.parquet                  task string (index) -> task_index
    meta/episodes/chunk-000/file-000.parquet   per episode: length, frame range, data and video file,
                                        time span in its video file, per-episode stats
    data/chunk-000/file-000.parquet     one row a step: the vectors, timestamp, indices
    videos/observation.images.<camera>/chunk-000/file-000.mp4   one camera's frames, episodes in a row
Files roll over to file-001, ... past LeRobot's default sizes (100 MB of data, 200 MB of video).
Everything is written into a temporary folder beside `out` and renamed to `out` at the end, so a
failed or killed export leaves no half dataset under the name.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import secrets
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trainer.data.augment import decode_jpeg
from trainer.data.replay import ReplayBuffer
from trainer.export.stats import Stats, aggregate, image_stats, to_lists, vector_stats
from trainer.export.video import VideoFile, VideoSettings

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's default)
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
# zarr `data/<name>` -> LeRobot feature; a training config of LeRobot reads observation.* and action.
VECTORS = {"observation.state": "state", "action": "action", "observation.ee_pose": "ee_pose",
           "observation.hand_joints": "hand_joints"}
SCALARS = {"valid": ("valid", "bool"), "t_ns": ("t_ns", "int64")}
INDEX_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                  "index": "int64", "task_index": "int64"}
STATS_FRAMES = 100  # frames per episode and camera sampled for the image statistics
ROT6 = ("r00", "r01", "r02", "r10", "r11", "r12")  # the 6-D rotation: first two rows of R


class ExportError(Exception):
    """The export cannot be made as asked; the message is one line saying what to do."""


@dataclass(frozen=True)
class ExportConfig:
    dataset: Path
    out: Path
    repo_id: str | None = None  # default: dexwild/<dataset name>
    fps: int | None = None  # default: the dataset's policy_hz
    video: VideoSettings = field(default_factory=VideoSettings)
    data_file_mb: float = 100.0
    video_file_mb: float = 200.0


@dataclass
class ExportSummary:
    out: Path
    repo_id: str
    fps: int
    episodes: int
    frames: int
    video_keys: list[str]
    tasks: list[str]
    seconds: float


def _fps(rb: ReplayBuffer, asked: int | None) -> int:
    hz = rb.attrs.get("policy_hz")
    if hz is None:
        if asked is None:
            raise ExportError(f"{rb.path} has no policy_hz attribute: give the step rate with --fps N")
        return asked
    if float(hz) != int(hz) or int(hz) < 1:
        raise ExportError(f"{rb.path}: policy_hz {hz} is not a whole number of steps per second, which LeRobot needs")
    if asked is not None and asked != int(hz):
        raise ExportError(f"--fps {asked} differs from the dataset's policy_hz {int(hz)}: its actions are one "
                          f"step at that rate apart, so the export keeps it (leave --fps out)")
    return int(hz)


def _mb(x: float) -> float | int:
    return int(x) if float(x).is_integer() else x  # LeRobot writes whole numbers


def _names(rb: ReplayBuffer, widths: dict[str, int]) -> dict[str, list[str]]:
    """Per-dimension names of the vectors, from the layout of docs/FORMAT.md; a layout this code does
    not know (another width) gets plain `<feature>_<i>` names rather than wrong ones."""
    sides, joints, h = rb.sides, list(rb.attrs["joint_names"]), int(rb.attrs.get("history", 1))
    xyz = ("x", "y", "z")
    known = {
        "action": [f"{s}_{n}" for s in sides for n in [f"ee_dpos_{a}" for a in xyz] + [f"ee_drot_{r}" for r in ROT6]
                   + [f"joint_{j}" for j in joints]],
        "state": [f"{s}_ee_pos_t-{k}_{a}" for s in sides for k in range(1, h + 1) for a in xyz]
                 + ([f"right_in_left_{n}" for n in [f"pos_{a}" for a in xyz] + [f"rot_{r}" for r in ROT6]]
                    if len(sides) == 2 else []),
        "ee_pose": [f"{s}_ee_{n}" for s in sides for n in [f"pos_{a}" for a in xyz] + [f"rot_{r}" for r in ROT6]],
        "hand_joints": [f"{s}_{j}" for s in sides for j in joints],
    }
    return {k: known[k] if len(known[k]) == w else [f"{k}_{i}" for i in range(w)] for k, w in widths.items()}


def _decode(rb: ReplayBuffer, camera: str, i: int, size: tuple[int, int]) -> np.ndarray | None:
    """Step i's frame as RGB; None for an invalid step (no JPEG: the video shows black, `valid` says so)."""
    jpeg = rb.image_array(camera, i)
    if len(jpeg) == 0:
        return None
    rgb = decode_jpeg(jpeg, f"{rb.path}: {camera} step {i}")  # DataError when damaged
    if rgb.shape[:2] != size:
        raise ExportError(f"{rb.path}: {camera} step {i} is {rgb.shape[1]}x{rgb.shape[0]}, not {size[1]}x{size[0]}")
    return rgb


class _Rolling:
    """chunk/file indices of the file being written for one stream (data, or one camera)."""

    def __init__(self) -> None:
        self.chunk = self.file = 0

    def advance(self) -> None:
        self.file += 1
        if self.file == CHUNKS_SIZE:
            self.chunk, self.file = self.chunk + 1, 0


class _Writer:
    """The export of one dataset into `root` (a fresh folder)."""

    def __init__(self, rb: ReplayBuffer, root: Path, config: ExportConfig, fps: int) -> None:
        import pyarrow as pa

        self.pa, self.rb, self.root, self.config, self.fps = pa, rb, root, config, fps
        self.widths = {z: int(rb.array(z).shape[1]) for z in VECTORS.values()}
        self.names = _names(rb, self.widths)
        self.cameras = rb.cameras
        self.keys = {c: f"observation.images.{c}" for c in self.cameras}
        n = rb.n_episodes
        tasks = list(rb.attrs.get("tasks") or [])
        self.episode_tasks = [str(tasks[e]) if e < len(tasks) and tasks[e] else "unknown" for e in range(n)]
        self.tasks = list(dict.fromkeys(self.episode_tasks))  # first-seen order -> task_index
        self.task_index = {t: i for i, t in enumerate(self.tasks)}
        ids = list(rb.attrs.get("episode_ids") or [])
        self.episode_ids = [str(ids[e]) if e < len(ids) else "" for e in range(n)]
        self.size = (rb.image_size, rb.image_size)
        fields = [(k, pa.list_(pa.float32(), self.widths[z])) for k, z in VECTORS.items()]
        fields += [(k, pa.bool_() if dt == "bool" else pa.int64()) for k, (_, dt) in SCALARS.items()]
        fields += [(k, pa.float32() if dt == "float32" else pa.int64()) for k, dt in INDEX_FEATURES.items()]
        self.schema = pa.schema(fields)
        self.data_roll, self.data_writer, self.data_bytes = _Rolling(), None, 0
        self.video_rolls = {c: _Rolling() for c in self.cameras}
        self.videos: dict[str, VideoFile] = {}

    # -- features ----------------------------------------------------------------------------------
    def features(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for key, z in VECTORS.items():
            out[key] = {"dtype": "float32", "shape": [self.widths[z]], "names": self.names[z]}
        for key, (_, dt) in SCALARS.items():
            out[key] = {"dtype": dt, "shape": [1], "names": None}
        h, w = self.size
        for c, key in self.keys.items():
            out[key] = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"],
                        "info": self.config.video.info(h, w, self.fps)}
        for key, dt in INDEX_FEATURES.items():
            out[key] = {"dtype": dt, "shape": [1], "names": None}
        return out

    # -- one episode -------------------------------------------------------------------------------
    def _columns(self, e: int, src: int, start: int, stop: int) -> dict[str, np.ndarray]:
        n = stop - start
        cols = {key: self.rb.array(z)[start:stop].astype(np.float32) for key, z in VECTORS.items()}
        cols.update({key: self.rb.array(z)[start:stop] for key, (z, _) in SCALARS.items()})
        frame = np.arange(n, dtype=np.int64)
        cols.update({"timestamp": (frame / self.fps).astype(np.float32), "frame_index": frame,
                     "episode_index": np.full(n, e, np.int64), "index": np.arange(start, stop, dtype=np.int64),
                     "task_index": np.full(n, self.task_index[self.episode_tasks[src]], np.int64)})
        return cols

    def _write_rows(self, cols: dict[str, np.ndarray]) -> dict[str, int]:
        import pyarrow.parquet as pq

        pa = self.pa
        if self.data_writer is not None and self.data_bytes >= self.config.data_file_mb * 2**20:
            self.data_writer.close()
            self.data_writer, self.data_bytes = None, 0
            self.data_roll.advance()
        r = self.data_roll
        if self.data_writer is None:
            path = self.root / DATA_PATH.format(chunk_index=r.chunk, file_index=r.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.data_writer = pq.ParquetWriter(path, self.schema, compression="snappy")
        arrays = []
        for f in self.schema:
            v = cols[f.name]
            if pa.types.is_fixed_size_list(f.type):
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1)), f.type.list_size))
            else:
                arrays.append(pa.array(v, type=f.type))
        self.data_writer.write_table(pa.Table.from_arrays(arrays, schema=self.schema))
        self.data_bytes += sum(int(v.nbytes) for v in cols.values())  # ~ uncompressed size, as LeRobot counts
        return {"data/chunk_index": r.chunk, "data/file_index": r.file}

    def _write_video(self, camera: str, start: int, stop: int) -> tuple[dict[str, Any], Stats]:
        key, r = self.keys[camera], self.video_rolls[camera]
        v = self.videos.get(camera)
        if v is not None and v.size_bytes() >= self.config.video_file_mb * 2**20:
            v.close()
            r.advance()
            v = None
        if v is None:
            path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=r.chunk, file_index=r.file)
            v = self.videos[camera] = VideoFile(path, self.fps, *self.size, self.config.video)
        begin = v.seconds
        sample = set(np.linspace(start, stop - 1, min(STATS_FRAMES, stop - start)).round().astype(int).tolist())
        kept = []
        for i in range(start, stop):
            rgb = _decode(self.rb, camera, i, self.size)
            v.add(rgb if rgb is not None else np.zeros(self.size + (3,), np.uint8))
            if i in sample and rgb is not None:
                kept.append(rgb[::2, ::2])  # half resolution is plenty for per-channel statistics
        stats = image_stats(np.stack(kept)) if kept else image_stats(np.zeros((1, 2, 2, 3), np.uint8))
        meta = {f"videos/{key}/chunk_index": r.chunk, f"videos/{key}/file_index": r.file,
                f"videos/{key}/from_timestamp": begin, f"videos/{key}/to_timestamp": v.seconds}
        return meta, stats

    # -- the whole dataset -------------------------------------------------------------------------
    def run(self) -> ExportSummary:
        t0 = time.monotonic()
        episodes, stats_parts = [], []
        for src in range(self.rb.n_episodes):
            start, stop = self.rb.episode_bounds(src)
            if stop <= start:  # LeRobot numbers episodes 0..E-1 with no gaps: an empty one is left out
                continue
            e = len(episodes)
            cols = self._columns(e, src, start, stop)
            row: dict[str, Any] = {"episode_index": e, "tasks": [self.episode_tasks[src]], "length": stop - start,
                                   "episode_id": self.episode_ids[src], **self._write_rows(cols),
                                   "dataset_from_index": start, "dataset_to_index": stop}
            ep_stats = {k: vector_stats(v) for k, v in cols.items()}
            for c in self.cameras:
                meta, ep_stats[self.keys[c]] = self._write_video(c, start, stop)
                row.update(meta)
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            row.update({f"stats/{k}/{s}": v.tolist() for k, st in ep_stats.items() for s, v in st.items()})
            episodes.append(row)
            stats_parts.append(ep_stats)
        if not episodes:
            raise ExportError(f"{self.rb.path} has no steps to export")
        self._close()
        frames = sum(r["length"] for r in episodes)
        self._write_meta(episodes, stats_parts, frames)
        return ExportSummary(self.config.out, self.repo_id, self.fps, len(episodes), frames,
                             list(self.keys.values()), self.tasks, time.monotonic() - t0)

    @property
    def repo_id(self) -> str:
        return self.config.repo_id or f"dexwild/{self.rb.path.name.removesuffix('.zarr')}"

    def _close(self) -> None:
        if self.data_writer is not None:
            self.data_writer.close()
            self.data_writer = None
        for v in self.videos.values():
            v.close()

    def abort(self) -> None:
        """Release the open files after a failure (their folder is removed next)."""
        with contextlib.suppress(Exception):
            self._close()

    def _write_meta(self, episodes: list[dict[str, Any]], parts: list[dict[str, Stats]], frames: int) -> None:
        import pandas as pd
        import pyarrow.parquet as pq

        meta = self.root / "meta"
        meta.mkdir(parents=True, exist_ok=True)
        # Vectors over all frames at once (exact quantiles); video stats from the episodes' samples.
        whole = {k: vector_stats(self.rb.array(z)) for k, z in VECTORS.items()}
        stats = {k: whole[k] if k in whole else aggregate([p[k] for p in parts]) for k in parts[0]}
        (meta / "stats.json").write_text(json.dumps(to_lists(stats), indent=2))
        pd.DataFrame({"task_index": range(len(self.tasks))}, index=pd.Index(self.tasks, name="task")
                     ).to_parquet(meta / "tasks.parquet")
        path = self.root / EPISODES_PATH
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(self.pa.Table.from_pylist(episodes), path, compression="snappy")
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": self._robot_type(), "total_episodes": len(episodes),
            "total_frames": frames, "total_tasks": len(self.tasks), "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": _mb(self.config.data_file_mb), "video_files_size_in_mb": _mb(self.config.video_file_mb),
            "fps": self.fps, "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.cameras else None, "features": self.features(),
            "dexwild": {"source": str(self.rb.path), "embodiment": self.rb.embodiment, "sides": self.rb.sides,
                        "hand": self.rb.attrs.get("hand"), "joint_names": list(self.rb.attrs["joint_names"]),
                        "normalization": self.rb.attrs.get("normalization"),
                        "config_fingerprint": self.rb.attrs.get("config_fingerprint")},
        }
        (meta / "info.json").write_text(json.dumps(info, indent=4))

    def _robot_type(self) -> str:
        hand = self.rb.attrs.get("hand", "hand")
        return f"dexwild_{self.rb.embodiment}_{hand}_{'_'.join(self.rb.sides)}"


def export_lerobot(config: ExportConfig) -> ExportSummary:
    """Write `config.dataset` as a LeRobot dataset at `config.out` (which must not exist or be empty).

    Raises DataError (trainer.data) for a dataset path that is not a dexwild dataset and ExportError
    for the rest; either way nothing at `out` or in the dataset is touched."""
    out = Path(config.out).expanduser().absolute()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"{out} already exists and is not empty: give a new folder for the export")
    rb = ReplayBuffer(config.dataset)  # DataError: missing, or not a dexwild dataset
    if out.is_relative_to(rb.path.absolute()):
        raise ExportError(f"{out} is inside the dataset {rb.path}: give a folder outside it")
    fps = _fps(rb, config.fps)
    try:
        import av  # noqa: F401
        import pandas  # noqa: F401
        import pyarrow  # noqa: F401
    except ImportError as e:
        raise ExportError(f"the LeRobot export needs {e.name}: pip install -e '.[lerobot-export]'") from None
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}-{secrets.token_hex(4)}"
    tmp.mkdir()  # with the umask's mode, which the export keeps
    writer = None
    try:
        writer = _Writer(rb, tmp, dataclasses.replace(config, out=out), fps)
        summary = writer.run()
        os.replace(tmp, out)  # onto a missing or empty folder: atomic on one file system
    except BaseException:
        if writer is not None:
            writer.abort()
        shutil.rmtree(tmp, ignore_errors=True)  # only our own temporary folder
        raise
    return summary
