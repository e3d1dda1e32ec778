"""The dataset writer's palm frames: written episode by episode in whole chunks (never the whole
dataset's images in memory), byte for byte in step order, whether the frames come with the outcomes
or are fetched from the processing cache as the writer reaches them."""
from __future__ import annotations

import weakref

import numpy as np
import pytest

from trainer.process.config import ProcessConfig
from trainer.process.dataset import IMAGE_BYTES_PER_CHUNK, Dataset, held_images, write_dataset
from trainer.process.episode import KEPT, EpisodeOutcome
from trainer.process.images import pack
from trainer.process.runner import _cached_images, _load, _save
from tests.dataset_helpers import CAMERAS, frames_back, kept_episode


@pytest.fixture(scope="module")
def episodes() -> tuple[list[EpisodeOutcome], dict[str, dict[str, list[bytes]]]]:
    config = ProcessConfig()
    made = [kept_episode(f"test-20260101T000000Z-{i:03d}", 300 + 40 * i, i, config) for i in range(4)]
    return [o for o, _ in made], {o.episode_id: f for o, f in made}


def test_frames_cross_chunk_boundaries_and_read_back_byte_for_byte(episodes, tmp_path):
    outcomes, frames = episodes
    per_camera = sum(len(b) for f in frames.values() for b in f[CAMERAS[0]])
    assert per_camera > 2 * IMAGE_BYTES_PER_CHUNK  # episodes start and end inside chunks
    summary = write_dataset(tmp_path / "human-right.zarr", outcomes, ProcessConfig())
    assert summary.episodes == 4
    assert frames_back(summary.path) == frames
    ds = Dataset(summary.path)
    assert ds.image(CAMERAS[1], 5) == frames[outcomes[0].episode_id][CAMERAS[1]][5]  # the reader's own way
    for c in CAMERAS:
        offsets = ds.root["images"][c]["offsets"][:]
        assert len(offsets) == summary.steps + 1 and int(offsets[-1]) == ds.root["images"][c]["data"].shape[0]


def test_frames_fetched_one_episode_at_a_time_give_the_same_dataset(episodes, tmp_path):
    """The writer asks for each episode's frames when it reaches them and lets them go before it
    asks for the next: no two episodes' frames are alive at once."""
    outcomes, frames = episodes
    by_id = {o.episode_id: o for o in outcomes}
    alive: set[int] = set()
    alive_at_each_call: list[int] = []

    def fetch(o: EpisodeOutcome, camera: str) -> tuple[np.ndarray, np.ndarray]:
        alive_at_each_call.append(len(alive))
        data, offsets = held_images(by_id[o.episode_id], camera)
        data = data.copy()  # a fresh array per call, as the cache's reader gives
        alive.add(id(data))
        weakref.finalize(data, alive.discard, id(data))
        return data, offsets

    bare = [EpisodeOutcome(o.episode_id, o.status, o.reasons, o.stats, arrays=o.arrays) for o in outcomes]
    lazy = write_dataset(tmp_path / "lazy.zarr", bare, ProcessConfig(), images=fetch)
    assert alive_at_each_call == [0] * (len(outcomes) * len(CAMERAS))
    assert frames_back(lazy.path) == frames
    held = write_dataset(tmp_path / "held.zarr", outcomes, ProcessConfig())
    a, b = Dataset(lazy.path), Dataset(held.path)
    for name in ("action", "state", "ee_pose", "hand_joints", "valid", "t_ns"):
        np.testing.assert_array_equal(a.array(name), b.array(name))


def test_the_runner_reads_frames_from_its_cache_only_when_writing(episodes, tmp_path):
    outcomes, frames = episodes
    work = tmp_path / "work"
    work.mkdir()
    for o in outcomes:
        _save(work, "0" * 64, o, {})
    loaded = [_load(work, o.episode_id) for o in outcomes]
    assert all(not o.images and o.arrays["valid"].shape == (o.stats["steps"],) for o in loaded)
    summary = write_dataset(tmp_path / "cached.zarr", loaded, ProcessConfig(), images=_cached_images(work))
    assert frames_back(summary.path) == frames


def test_frames_that_do_not_match_the_steps_are_refused_bykept_episode(episodes, tmp_path):
    outcomes, _ = episodes
    short = EpisodeOutcome(outcomes[1].episode_id, KEPT, [], outcomes[1].stats, arrays=outcomes[1].arrays,
                           images={c: pack([b"x"] * 10) for c in CAMERAS})
    with pytest.raises(ValueError, match=f"episode {outcomes[1].episode_id}: the right_palm_thumb frames do not match its steps"):
        write_dataset(tmp_path / "bad.zarr", [outcomes[0], short], ProcessConfig())
    assert not (tmp_path / "bad.zarr").exists()  # nothing swapped in,
    assert not list((tmp_path / ".builds").iterdir())  # and the half-written build is gone
