"""A rebuild never changes a dataset under a reader: `<name>.zarr` links to the current build, a
training reader (trainer/data/replay.py) reads the build it opened to the end, its DataLoader
workers open that same build, and the writer removes an old build only once nobody holds it."""
from __future__ import annotations

import gc
import multiprocessing as mp
import pickle
import shutil
from dataclasses import replace

import numpy as np
import pytest
import zarr

from trainer.data import replay
from trainer.data.replay import ReplayBuffer
from trainer.process import dataset_builds
from trainer.process.config import ProcessConfig
from trainer.process.dataset import write_dataset
from trainer.process.runner import _drop_stale, _save, build_datasets
from tests.dataset_helpers import CAMERAS, frames_back, kept_episode


@pytest.fixture(scope="module")
def generations():
    """Three sets of kept episodes, each later one with one more. The second adds one that sorts
    first (another collector's), which moves every frame of the others within the store."""
    config = ProcessConfig()
    ids = ["test-20260101T000000Z-001", "test-20260101T000000Z-002", "test-20251231T000000Z-000",
           "test-20260101T000000Z-003"]
    made = [kept_episode(eid, 200 + 30 * i, 100 + i, config) for i, eid in enumerate(ids)]
    outcomes = [o for o, _ in made]
    frames = {o.episode_id: f for o, f in made}
    return [outcomes[:2], outcomes[:3], outcomes[:4]], frames


def _reader_frames(buf: ReplayBuffer) -> dict[str, dict[str, list[bytes]]]:
    ends = buf.episode_ends
    out = {}
    for i, eid in enumerate(buf.attrs["episode_ids"]):
        start = int(ends[i - 1]) if i else 0
        out[eid] = {c: [buf.image(c, k) for k in range(start, int(ends[i]))] for c in CAMERAS}
    return out


def _worker_frames(state: bytes, q) -> None:
    """In a spawned process, as a DataLoader worker gets the buffer: pickled."""
    buf = pickle.loads(state)
    q.put((str(buf.build), _reader_frames(buf)))


def test_the_dataset_is_a_link_to_its_current_build(generations, tmp_path):
    (first, second, _), frames = generations
    path = tmp_path / "human-right.zarr"
    write_dataset(path, first, ProcessConfig())
    one = dataset_builds.current(path)
    assert path.is_symlink() and one.parent.name == dataset_builds.BUILDS == replay.BUILDS
    write_dataset(path, second, ProcessConfig())
    two = dataset_builds.current(path)
    assert two != one and not one.exists()  # nobody read the first: removed by the second build
    assert dataset_builds.builds_of(path) == [two]
    assert frames_back(path) == {o.episode_id: frames[o.episode_id] for o in second}
    assert zarr.open_group(str(path), mode="r").attrs["episode_ids"] == sorted(o.episode_id for o in second)


def test_a_reader_and_its_workers_keep_their_build_through_rebuilds(generations, tmp_path):
    (first, second, third), frames = generations
    path = tmp_path / "human-right.zarr"
    write_dataset(path, first, ProcessConfig())
    buf = ReplayBuffer(path)
    assert buf.n_episodes == 2
    state = pickle.dumps(buf)  # before the rebuilds: what a worker started now would get
    write_dataset(path, second, ProcessConfig())
    write_dataset(path, third, ProcessConfig())
    want = {o.episode_id: frames[o.episode_id] for o in first}
    # The reader's index and every frame it reads are the first build's, read after two rebuilds
    # (when the rebuild replaced the store under it, half of such frames came back as other frames).
    assert buf.n_episodes == 2 and _reader_frames(buf) == want
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_worker_frames, args=(state, q))
    p.start()
    build, got = q.get(timeout=120)
    p.join(60)
    assert build == str(buf.build) and got == want
    # Held: the first build stays; the second, which nobody read, was removed by the third.
    assert dataset_builds.builds_of(path) == sorted([buf.build, dataset_builds.current(path).resolve()])
    fresh = ReplayBuffer(path)
    assert fresh.n_episodes == 4 and fresh.build != buf.build
    buf.close()
    del buf
    gc.collect()
    write_dataset(path, third, ProcessConfig())  # the next build finds the first unread: gone
    assert dataset_builds.builds_of(path) == sorted([fresh.build, dataset_builds.current(path).resolve()])
    fresh.close()


def test_a_folder_from_before_builds_becomes_the_oldest_build(generations, tmp_path):
    """A plain folder where the link goes (an older version's dataset, or a copy) is read as it is;
    the next rebuild moves it among the builds, where it stays while read. Its readers' paths then
    name the new build, so they stop with one line instead of reading other frames."""
    (first, second, _), frames = generations
    path = tmp_path / "human-right.zarr"
    write_dataset(path, first, ProcessConfig())
    shutil.copytree(dataset_builds.current(path), tmp_path / "copied.zarr")
    path.unlink()
    (tmp_path / "copied.zarr").rename(path)
    old = ReplayBuffer(path)
    assert old.build == path and old.n_episodes == 2
    state = pickle.dumps(old)
    write_dataset(path, second, ProcessConfig())
    assert path.is_symlink() and frames_back(path) == {o.episode_id: frames[o.episode_id] for o in second}
    legacy = [b for b in dataset_builds.builds_of(path) if b != dataset_builds.current(path).resolve()]
    assert len(legacy) == 1 and ".00000000T000000Z-" in legacy[0].name  # kept: `old` holds it
    with pytest.raises(replay.DataError, match="replaced by a rebuild while it read it; start the run again"):
        old.image(CAMERAS[1], 0)  # a chunk not mapped before
    with pytest.raises(replay.DataError, match="replaced by a rebuild"):
        pickle.loads(state)  # a worker started now
    old.close()
    write_dataset(path, second, ProcessConfig(), frames_key=None)
    assert len(dataset_builds.builds_of(path)) == 1


def test_a_build_being_written_is_never_pruned(generations, tmp_path):
    (first, second, _), _ = generations
    path = tmp_path / "human-right.zarr"
    writing = dataset_builds.new_build(path)  # another writer's, half-way
    write_dataset(path, first, ProcessConfig())
    write_dataset(path, second, ProcessConfig())
    assert writing.folder.is_dir() and writing.folder in dataset_builds.builds_of(path)
    writing.abandon()
    assert not writing.folder.exists() and not dataset_builds.lock_of(writing.folder).exists()


def test_a_training_run_reads_one_build_in_its_split_and_loaders(generations, tmp_path):
    """pin_datasets, as `dexwild train` calls it first: the held-out split, the loaders and their
    workers all read the build it pinned, though a rebuild comes between them."""
    from trainer.data.loader import DataConfig, DatasetSpec, open_datasets
    from trainer.train.ddp import Dist
    from trainer.train.loop import pin_datasets
    from trainer.train.validate import split_episodes

    (first, second, _), _ = generations
    path = tmp_path / "human-right.zarr"
    write_dataset(path, first, ProcessConfig())
    data, pins = pin_datasets(DataConfig(datasets=[DatasetSpec(path)], num_workers=0), Dist())
    write_dataset(path, second, ProcessConfig())  # an episode that sorts first: all indices shift
    split = split_episodes(data, 0.5)
    buffers = open_datasets(split.train)[0]
    assert split.train.datasets[0].episodes == [0] and split.held_out[0][1].episodes == [1]
    assert buffers[0].build == pins[0].build and buffers[0].attrs["episode_ids"] == sorted(o.episode_id for o in first)
    assert pickle.loads(pickle.dumps(buffers[0])).build == pins[0].build
    assert ReplayBuffer(path).n_episodes == 3  # a new run gets the new build
    for b in (*buffers, *pins):
        b.close()


def test_a_dataset_no_episode_fills_is_removed_but_a_held_build_waits(generations, tmp_path):
    (first, _, _), frames = generations
    out = tmp_path / "datasets"
    out.mkdir()
    path = out / "human-right.zarr"
    write_dataset(path, first, ProcessConfig())
    (out / "robot-right.zarr.writing").mkdir()  # left by a killed run of the old layout
    buf = ReplayBuffer(path)
    _drop_stale(out, [])  # the run kept no human episode
    assert not path.exists() and not path.is_symlink() and not (out / "robot-right.zarr.writing").exists()
    assert dataset_builds.builds_of(path) == [buf.build]  # still read
    assert _reader_frames(buf) == {o.episode_id: frames[o.episode_id] for o in first}
    buf.close()
    _drop_stale(out, [])
    assert dataset_builds.builds_of(path) == []


def test_a_pickled_reader_whose_build_is_gone_says_so(generations, tmp_path):
    (first, second, _), _ = generations
    path = tmp_path / "human-right.zarr"
    write_dataset(path, first, ProcessConfig())
    buf = ReplayBuffer(path)
    state = pickle.dumps(buf)
    buf.close()
    write_dataset(path, second, ProcessConfig())  # nobody holds the first now: removed
    with pytest.raises(replay.DataError, match="the build this run opened .* is gone; start the run again"):
        pickle.loads(state)
    assert np.all(ReplayBuffer(path).episode_ends > 0)


def test_an_unchanged_dataset_keeps_its_build(generations, tmp_path):
    """A run that changes nothing in a dataset (it changed another one, or nothing) keeps its
    build: no frame copied again, and readers' builds are not multiplied."""
    (first, second, _), frames = generations
    path = tmp_path / "human-right.zarr"
    config = ProcessConfig()
    write_dataset(path, first, config, frames_key="k1")
    kept = dataset_builds.current(path)
    write_dataset(path, first, config, frames_key="k1")
    assert dataset_builds.current(path) == kept and dataset_builds.builds_of(path) == [kept.resolve()]
    for changed in ({"config": replace(config, clip_percentiles=(5.0, 95.0))},  # other actions and attributes
                    {"frames_key": "k2"},  # other frames (an episode's file changed)
                    {"frames_key": None}):  # no key: nothing can be vouched for
        write_dataset(path, first, **({"config": config, "frames_key": "k1"} | changed))
        assert dataset_builds.current(path) != kept, changed
        kept = dataset_builds.current(path)
    assert frames_back(path) == {o.episode_id: frames[o.episode_id] for o in first}


def test_the_runner_keeps_builds_whose_episodes_did_not_change(generations, tmp_path):
    (first, second, _), _ = generations
    work, out = tmp_path / "work", tmp_path / "datasets"
    work.mkdir()
    records = {o.episode_id: _save(work, f"{i:064x}", o, {}) for i, o in enumerate(second)}
    robot = kept_episode("test-20260101T000000Z-900", 150, 9, ProcessConfig())[0]
    robot.stats = robot.stats | {"embodiment": "robot"}
    records[robot.episode_id] = _save(work, "f" * 64, robot, {})
    build_datasets(out, work, records, ProcessConfig())
    links = {p.name: dataset_builds.current(p) for p in out.glob("*.zarr")}
    assert sorted(links) == ["human-right.zarr", "robot-right.zarr"]
    build_datasets(out, work, records, ProcessConfig())  # nothing new: both kept
    assert {p.name: dataset_builds.current(p) for p in out.glob("*.zarr")} == links
    records[first[0].episode_id] = _save(work, "e" * 64, first[0], {})  # one human episode's file changed
    build_datasets(out, work, records, ProcessConfig())
    now = {p.name: dataset_builds.current(p) for p in out.glob("*.zarr")}
    assert now["robot-right.zarr"] == links["robot-right.zarr"] and now["human-right.zarr"] != links["human-right.zarr"]


def test_a_resume_on_a_rebuilt_dataset_says_so(generations, tmp_path):
    from trainer.data.loader import DataConfig, DatasetSpec
    from trainer.policy.config import config_to_dict
    from trainer.train.ddp import Dist
    from trainer.train.loop import pin_datasets, rebuilt_since

    (first, second, _), _ = generations
    path = tmp_path / "human-right.zarr"
    write_dataset(path, first, ProcessConfig())
    data, pins = pin_datasets(DataConfig(datasets=[DatasetSpec(path)], num_workers=0), Dist())
    ckpt = {"config": {"data": config_to_dict(data)}}  # as a checkpoint records the run's config
    assert rebuilt_since(ckpt, data) == []
    for b in pins:
        b.close()
    write_dataset(path, second, ProcessConfig())
    again, pins = pin_datasets(DataConfig(datasets=[DatasetSpec(path)], num_workers=0), Dist())
    lines = rebuilt_since(ckpt, again)
    assert len(lines) == 1 and lines[0].startswith(f"{path}: rebuilt since the checkpoint (build {data.datasets[0].build.name} then")
    assert rebuilt_since({"config": {}}, again) == []  # a checkpoint from before builds
    for b in pins:
        b.close()
