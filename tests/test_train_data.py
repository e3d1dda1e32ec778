"""Training data (trainer/data): the dataset reader, sample windows, normalizers, the co-training
sampler, augmentation and the DataLoader, on datasets processed from simulated episodes."""
from __future__ import annotations

import math
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torchvision.transforms.v2.functional as TF
import zarr
from scipy.spatial.transform import Rotation

from tests.helpers import one_line
from trainer.data import (
    AugmentConfig,
    CoTrainingSampler,
    DataConfig,
    DataError,
    DatasetSpec,
    Normalizer,
    ReplayBuffer,
    make_loader,
    replay,
    robot_count,
)
from trainer.data.augment import adjust, decode_jpeg
from trainer.data.normalize import Range
from trainer.data.samples import STARTS_BLOCK, Poses, action_chunks, sample_starts, state_rows
from trainer.process import dataset as writer

TA = 48


@pytest.fixture(scope="module")
def stores(cotraining_datasets, tmp_path_factory) -> dict[str, Path]:
    """human-right and robot-right datasets (tests/conftest.py), and a folder for changed copies."""
    return {**cotraining_datasets, "tmp": tmp_path_factory.mktemp("train_data")}


def _variant(stores, name: str, src: str = "robot") -> tuple[Path, zarr.Group]:
    """A copy of a dataset to change, opened for writing."""
    dst = stores["tmp"] / f"{name}.zarr"
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(stores[src], dst)
    return dst, zarr.open_group(str(dst), mode="r+")


def _config(stores, robot: float = 1.0, human: float = 2.0, **kw) -> DataConfig:
    kw = {"batch_size": 6, "num_workers": 0, "seed": 3, **kw}
    return DataConfig(datasets=[DatasetSpec(stores["robot"], "robot", robot), DatasetSpec(stores["human"], "human", human)], **kw)


def _batches(loader, n: int) -> list[dict[str, torch.Tensor]]:
    it = iter(loader)
    return [next(it) for _ in range(n)]


def _same(a: list[dict], b: list[dict]) -> bool:
    return all(x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x) for x, y in zip(a, b))


# ---- the reader ------------------------------------------------------------------------------------
def test_reader_agrees_with_the_writer_and_maps_images(stores):
    assert (replay.FORMAT, replay.VERSION) == (writer.FORMAT, writer.VERSION)
    buf = ReplayBuffer(stores["human"])
    root = zarr.open_group(str(stores["human"]), mode="r")
    assert buf.n_steps == int(root["meta/episode_ends"][-1]) and buf.n_episodes == 2
    assert (buf.action_dim, buf.state_dim, buf.cameras) == (26, 3, ["right_palm_pinky", "right_palm_thumb"])
    off = root["images/right_palm_thumb/offsets"][:]
    for i in (0, 57, buf.n_steps - 1):
        assert buf.image("right_palm_thumb", i) == bytes(root["images/right_palm_thumb/data"][int(off[i]):int(off[i + 1])])
    assert buf._blobs["right_palm_thumb"].keyfmt is not None  # memory-mapped chunk files, not zarr reads
    assert decode_jpeg(buf.image_array("right_palm_thumb", 3)).shape == (224, 224, 3)
    # Pickled (to a worker) it is its path and attributes only, never the arrays it read.
    assert len(pickle.dumps(buf)) < 10_000
    assert pickle.loads(pickle.dumps(buf)).image("right_palm_pinky", 10) == buf.image("right_palm_pinky", 10)


def test_reader_handles_jpegs_across_chunks_and_compressed_blobs(stores):
    path, root = _variant(stores, "rechunked", "human")
    for cam, chunks, compressors in (("thumb", 5000, None), ("pinky", 100_000, "auto")):  # auto: zstd
        g = root[f"images/right_palm_{cam}"]
        g.create_array("data", data=g["data"][:], chunks=(chunks,), overwrite=True, compressors=compressors)
    buf, ref = ReplayBuffer(path), ReplayBuffer(stores["human"])
    steps = range(0, ref.n_steps, 7)
    for cam in ref.cameras:
        assert [buf.image(cam, i) for i in steps] == [ref.image(cam, i) for i in steps]
    assert buf._blobs["right_palm_thumb"].keyfmt is not None  # many JPEGs span two 5000-byte chunks
    assert buf._blobs["right_palm_pinky"].keyfmt is None  # compressed: read through zarr


# ---- samples ---------------------------------------------------------------------------------------
def _scipy_chunk(ee: np.ndarray, joints: np.ndarray, t: int, last: int) -> np.ndarray:
    """The chunk at t computed independently: scipy rotations from the stored rows (one hand)."""
    def pose(i):
        a, b = ee[i, 3:6].astype(float), ee[i, 6:9].astype(float)
        return ee[i, :3].astype(float), Rotation.from_matrix(np.stack([a, b, np.cross(a, b)]))
    p0, r0 = pose(t)
    rows = []
    for k in range(TA):
        j = min(t + k + 1, last)
        p, r = pose(j)
        rel = (r0.inv() * r).as_matrix()
        rows.append(np.concatenate([r0.inv().apply(p - p0), rel[0], rel[1], joints[j]]))
    return np.array(rows)


def test_action_chunk_is_the_composition_of_absolute_poses(stores):
    buf = ReplayBuffer(stores["robot"])
    ee, joints, valid, ends = buf.array("ee_pose"), buf.array("hand_joints"), buf.array("valid"), buf.episode_ends
    starts = sample_starts(valid, ends, TA)
    picks = np.random.default_rng(0).choice(starts, 12, replace=False)
    chunks, _ = action_chunks(Poses(ee, joints, 1), picks, valid, ends, TA)
    for t, chunk in zip(picks, chunks):
        last = int(ends[np.searchsorted(ends, t, side="right")]) - 1
        np.testing.assert_allclose(chunk, _scipy_chunk(ee, joints, int(t), last), atol=2e-5)
    # The first step's joints are the stored per-step action's (that part is never clipped).
    np.testing.assert_array_equal(chunks[:, 0, 9:], buf.array("action")[picks, 9:])


def test_sample_starts_of_a_large_dataset_are_those_of_the_definition():
    """Over several of its blocks: a valid step is a start when its chunk holds at least one real step."""
    rng = np.random.default_rng(3)
    ends = np.cumsum(rng.integers(20, 400, 700))  # ~150k steps, over two blocks
    valid = rng.random(int(ends[-1])) > 0.3
    for a, b in zip(np.concatenate([[0], ends[:-1]])[::7], ends[::7]):  # long invalid runs too
        valid[a + (b - a) // 2 : b] = False
    got = sample_starts(valid, ends, TA)
    last = np.repeat(ends - 1, np.diff(np.concatenate([[0], ends])))
    want = [t for t in np.flatnonzero(valid) if valid[t + 1 : min(t + TA, int(last[t])) + 1].any()]
    assert len(valid) > 2 * STARTS_BLOCK and got.tolist() == want


def test_chunks_are_padded_and_masked_at_episode_ends(stores):
    buf = ReplayBuffer(stores["human"])
    valid, ends = buf.array("valid"), buf.episode_ends
    assert valid.all()
    starts = sample_starts(valid, ends, TA)
    assert not np.isin(ends - 1, starts).any() and np.isin(ends[:-1], starts).all()  # no last steps; firsts yes
    poses = Poses(buf.array("ee_pose"), buf.array("hand_joints"), 1)
    e0 = int(ends[0])
    for real in (1, 5, TA - 1, TA):
        t = e0 - 1 - real
        (chunk,), (mask,) = action_chunks(poses, np.array([t]), valid, ends, TA)
        assert mask.tolist() == [True] * real + [False] * (TA - real)
        assert (chunk[real:] == chunk[real - 1]).all()  # padding repeats the last real action
    # A chunk never reads the next episode: the first start of episode 1 is relative to itself.
    (chunk,), _ = action_chunks(poses, np.array([e0]), valid, ends, TA)
    assert np.abs(chunk[0, :3]).max() < 0.05


def test_invalid_steps_are_never_starts_and_are_masked_inside_chunks(stores):
    path, root = _variant(stores, "gappy")
    valid = root["data/valid"][:]
    valid[20:25] = False
    root["data/valid"][:] = valid
    buf = ReplayBuffer(path)
    ends = buf.episode_ends
    starts = sample_starts(buf.array("valid"), ends, TA)
    assert not np.isin(np.arange(20, 25), starts).any() and 19 in starts
    _, (mask,) = action_chunks(Poses(buf.array("ee_pose"), buf.array("hand_joints"), 1), np.array([10]),
                               buf.array("valid"), ends, TA)
    assert np.flatnonzero(~mask).tolist() == list(range(9, 14))  # steps 20..24 of the chunk from 10


def test_state_rows_repeat_the_episode_start(stores):
    buf = ReplayBuffer(stores["human"])
    state, ends = buf.array("state"), buf.episode_ends
    e0 = int(ends[0])
    rows = state_rows(state, np.array([0, 1, 40, e0, e0 + 1]), ends, 3)
    np.testing.assert_array_equal(rows[0], state[[0, 0, 0]])
    np.testing.assert_array_equal(rows[1], state[[0, 0, 1]])
    np.testing.assert_array_equal(rows[2], state[[38, 39, 40]])
    np.testing.assert_array_equal(rows[3], state[[e0] * 3])
    np.testing.assert_array_equal(rows[4], state[[e0, e0, e0 + 1]])


# ---- the co-training sampler -------------------------------------------------------------------------
@pytest.mark.parametrize("batch, w_robot, w_human, robots", [
    (256, 1, 2, 85), (7, 1, 2, 2), (33, 1, 2, 11), (1, 1, 2, 0), (2, 1, 2, 1), (5, 1, 1, 2),  # 2.5: to even
    (32, 0, 1, 0), (32, 1, 0, 32), (10, 0.3, 0.7, 3)])
def test_robot_share_is_exact_in_every_batch(batch, w_robot, w_human, robots):
    assert robot_count(batch, w_robot, w_human) == robots
    starts = [np.arange(50), np.arange(100, 180), np.arange(7)]
    s = CoTrainingSampler(starts, ["robot", "human", "human"], [w_robot, w_human * 2 / 3, w_human / 3], batch, seed=1)
    seen = 0
    for _, keys in zip(range(300), s):
        assert len(keys) == batch
        n_robot = sum(d == 0 for d, _, _ in keys)
        assert n_robot == robots
        assert all(step in starts[d] for d, step, _ in keys)
        seen += n_robot
    assert seen == 300 * robots


def test_human_datasets_mix_by_weight_exactly():
    w = [1.0, 1.0, 0.6, 0.4]  # robot, then three human datasets: quotas 10.5, 6.3, 4.2 of 21
    s = CoTrainingSampler([np.arange(40)] * 4, ["robot", "human", "human", "human"], w, 32, seed=5)
    quota = np.array([11, 10.5, 6.3, 4.2])
    total = np.zeros(4)
    for b in range(1000):
        c = s.counts(b)
        assert c.sum() == 32 and c[0] == 11
        assert np.all((c == np.floor(quota)) | (c == np.ceil(quota))), c
        total += c
        assert np.all(np.abs(total - (b + 1) * quota) < 1.0 + 1e-9), (b, total)  # never a sample behind
    drawn = np.bincount([d for keys in (s.batch(b) for b in range(50)) for d, _, _ in keys], minlength=4)
    assert drawn.tolist() == [int(x) for x in sum(s.counts(b) for b in range(50))]
    assert s.counts(17).tolist() == CoTrainingSampler([np.arange(3)] * 4, ["robot"] + ["human"] * 3, w, 32, seed=9).counts(17).tolist()


def test_sampling_is_with_replacement_and_uniform():
    s = CoTrainingSampler([np.arange(10) * 3], ["robot"], [1.0], 50, seed=2)
    hits = np.bincount([step // 3 for keys in (s.batch(b) for b in range(40)) for _, step, _ in keys], minlength=10)
    assert hits.sum() == 2000 and hits.min() > 150 and hits.max() < 250
    assert len({seed for _, _, seed in s.batch(0)}) == 50  # every draw its own augmentation seed


def test_sampler_resume_continues_the_same_sequence():
    args = ([np.arange(30), np.arange(60), np.arange(9)], ["robot", "human", "human"], [1, 1.5, 0.5], 9)
    straight = CoTrainingSampler(*args, seed=4)
    ref = [b for _, b in zip(range(300), straight)]
    first = CoTrainingSampler(*args, seed=4)
    for _ in zip(range(270), first):
        pass
    state = pickle.loads(pickle.dumps(first.state_dict()))
    resumed = CoTrainingSampler(*args, seed=0)
    resumed.load_state_dict(state)
    assert [b for _, b in zip(range(30), resumed)] == ref[270:]
    assert CoTrainingSampler(*args, seed=4).batch(299) == ref[299]  # a pure function of the batch index
    other = CoTrainingSampler(args[0], args[1], [1, 1, 1], 9)
    assert "resume with the same datasets, weights and batch size" in one_line(DataError, lambda: other.load_state_dict(state))


# ---- normalization -----------------------------------------------------------------------------------
def test_normalization_round_trip_per_dataset(stores):
    loader = make_loader(_config(stores))
    robot, human = loader.normalizers
    assert loader.robot_normalizer is robot and robot.embodiment == "robot" and human.embodiment == "human"
    assert not np.allclose(robot.ranges["action"].min, human.ranges["action"].min)  # each its own statistics
    for norm, path in ((robot, stores["robot"]), (human, stores["human"])):
        buf = ReplayBuffer(path)
        starts = sample_starts(buf.array("valid"), buf.episode_ends, TA)
        chunks, mask = action_chunks(Poses(buf.array("ee_pose"), buf.array("hand_joints"), 1), starts,
                                     buf.array("valid"), buf.episode_ends, TA)
        n = norm.normalize("action", chunks[mask])
        assert n.min() >= -1 - 1e-5 and n.max() <= 1 + 1e-5 and n.min() < -0.99 and n.max() > 0.99
        np.testing.assert_allclose(norm.unnormalize("action", n), chunks[mask], atol=1e-5)
        t = torch.from_numpy(chunks[:3])
        assert torch.allclose(norm.unnormalize("action", norm.normalize("action", t)), t, atol=1e-5)
        again = Normalizer.from_dict(pickle.loads(pickle.dumps(norm.to_dict())))
        np.testing.assert_array_equal(again.normalize("state", buf.array("state")), norm.normalize("state", buf.array("state")))
    const = Normalizer({"action": Range([0, 2.0], [1, 2.0]), "state": Range([5.0], [5.0])})
    x = np.array([[0.5, 2.0], [1.0, 2.0]])
    np.testing.assert_allclose(const.normalize("action", x), [[0, 0], [1, 0]])  # a constant dim maps to 0
    np.testing.assert_allclose(const.unnormalize("action", const.normalize("action", x)), x)
    assert "foreign or damaged checkpoint" in one_line(DataError, lambda: Normalizer.from_dict({"kind": "minmax", "action": {}}))


def test_batches_are_normalized_with_their_own_dataset(stores):
    loader = make_loader(_config(stores, batch_size=8, proprio_horizon=2))
    batch = next(iter(loader))
    keys = loader.sampler.batch(0)  # the DataLoader keeps the sampler's order
    assert batch["action"].shape == (8, TA, 26) and batch["state"].shape == (8, 2, 3)
    for i, (d, t, _) in enumerate(keys):
        buf, norm = loader.dataset.buffers[d], loader.normalizers[d]
        assert int(batch["dataset"][i]) == d and int(batch["embodiment"][i]) == (buf.embodiment == "robot")
        (chunk,), (mask,) = action_chunks(Poses(buf.array("ee_pose"), buf.array("hand_joints"), 1), np.array([t]),
                                          buf.array("valid"), buf.episode_ends, TA)
        np.testing.assert_allclose(batch["action"][i].numpy(), norm.normalize("action", chunk), atol=1e-6)
        assert batch["action_mask"][i].tolist() == mask.tolist()
        np.testing.assert_allclose(batch["state"][i].numpy(),
                                   norm.normalize("state", state_rows(buf.array("state"), np.array([t]), buf.episode_ends, 2)[0]), atol=1e-6)


# ---- images ------------------------------------------------------------------------------------------
def test_images_decode_to_the_configured_shape(stores):
    plain = make_loader(_config(stores, augmentation=AugmentConfig(enabled=False)), train=False)
    sample = plain.dataset[0]
    buf = plain.dataset.buffers[0]
    t = int(plain.dataset.starts[0][0])
    for c, cam in enumerate(plain.cameras):
        rgb = cv2.cvtColor(cv2.imdecode(buf.image_array(cam, t), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(sample["images"][c].numpy(), rgb.transpose(2, 0, 1))
    batch = next(iter(make_loader(_config(stores, image_size=96, batch_size=4))))
    assert batch["images"].shape == (4, 2, 3, 96, 96) and batch["images"].dtype == torch.float32
    assert 0.0 <= float(batch["images"].min()) and float(batch["images"].max()) <= 1.0 and batch["images"].std() > 0.05
    ds = make_loader(_config(stores)).dataset
    a, b, c = ds.sample(1, t, 7)["images"], ds.sample(1, t, 7)["images"], ds.sample(1, t, 8)["images"]
    assert torch.equal(a, b) and not torch.equal(a, c)  # reproducible from the sample's seed
    assert not torch.equal(a[0], ds.sample(1, t, None)["images"][0])  # augmented, not the eval view


@pytest.mark.parametrize("op, factor", [("brightness", 1.25), ("contrast", 0.7), ("saturation", 1.4), ("hue", 0.06), ("hue", -0.08)])
def test_jitter_matches_torchvision(stores, op, factor):
    rgb = decode_jpeg(ReplayBuffer(stores["human"]).image_array("right_palm_thumb", 30))
    ours = adjust(rgb, op, factor).astype(np.float32) / 255
    ref = getattr(TF, f"adjust_{op}")(torch.from_numpy(rgb.astype(np.float32) / 255).permute(2, 0, 1), factor)
    err = np.abs(ours - ref.permute(1, 2, 0).numpy())
    assert err.mean() < 1 / 255 and err.max() < (1 if op != "hue" else 8) / 255, (err.mean() * 255, err.max() * 255)
    assert np.abs(ours - rgb / 255).mean() > 4 / 255  # it did change the image


# ---- the loader --------------------------------------------------------------------------------------
def test_robot_share_holds_in_loaded_batches(stores):
    loader = make_loader(_config(stores, robot=1.0, human=2.0, batch_size=7))
    for batch in _batches(loader, 4):
        assert int(batch["embodiment"].sum()) == 2 and len(batch["embodiment"]) == 7
    two_humans = DataConfig(datasets=[DatasetSpec(stores["robot"], weight=0.0), DatasetSpec(stores["human"], weight=3.0),
                                      DatasetSpec(stores["human"], weight=1.0)], batch_size=8, num_workers=0)
    for batch in _batches(make_loader(two_humans), 3):
        assert np.bincount(batch["dataset"].numpy(), minlength=3).tolist() == [0, 6, 2]


def test_workers_give_the_same_batches_as_the_main_process(stores):
    ref = _batches(make_loader(_config(stores)), 4)
    assert _same(ref, _batches(make_loader(_config(stores, num_workers=2)), 4))
    assert _same(ref[:2], _batches(make_loader(_config(stores, num_workers=1, multiprocessing_context="spawn")), 2))
    assert not _same(ref[:1], _batches(make_loader(_config(stores, seed=4)), 1))


def test_loader_resume_continues_the_same_batches(stores):
    ref = _batches(make_loader(_config(stores)), 5)
    first = make_loader(_config(stores, num_workers=2))
    _batches(first, 2)  # its workers have prefetched batches beyond these two
    state = first.state_dict()
    assert state["sampler"]["position"] == 2
    resumed = make_loader(_config(stores, num_workers=2))
    resumed.load_state_dict(pickle.loads(pickle.dumps(state)))
    assert _same(ref[2:], _batches(resumed, 3))


def test_evaluation_pass_visits_every_valid_sample_once(stores):
    train = make_loader(_config(stores))
    ev = make_loader(_config(stores, batch_size=64), train=False, normalizers=train.normalizers)
    batches = list(ev)
    total = sum(len(s) for s in ev.dataset.starts)
    assert len(batches) == len(ev) == math.ceil(total / 64)
    assert sum(len(b["dataset"]) for b in batches) == total
    assert torch.cat([b["dataset"] for b in batches]).tolist() == sorted(torch.cat([b["dataset"] for b in batches]).tolist())
    assert ev.normalizers is train.normalizers


# ---- bad input: one line each ------------------------------------------------------------------------
def test_data_errors_are_one_clear_line(stores, tmp_path):
    def fails(cfg: DataConfig) -> str:
        return one_line(DataError, lambda: make_loader(cfg))

    def cfg(*paths, **kw):
        return DataConfig(datasets=[DatasetSpec(p) for p in paths], num_workers=0, **kw)

    assert "dataset not found" in fails(cfg(tmp_path / "nowhere.zarr"))
    (tmp_path / "plain").mkdir()
    assert "is not a dexwild dataset" in fails(cfg(tmp_path / "plain"))
    zarr.open_group(str(tmp_path / "other.zarr"), mode="w").attrs["format"] = "something-else"
    assert "is not a dexwild dataset" in fails(cfg(tmp_path / "other.zarr"))

    v1, root = _variant(stores, "leap_v1")
    root["data"].create_array("hand_joints", data=root["data/hand_joints"][:, :16], overwrite=True)
    root.attrs["joint_names"] = list(root.attrs["joint_names"])[:16]
    msg = fails(cfg(v1, stores["human"]))
    assert "action dims differ" in msg and "26-D" in msg and "25-D" in msg

    cams, root = _variant(stores, "other_cameras")
    root.attrs["cameras"] = ["right_palm_index", "right_palm_thumb"]
    msg = fails(cfg(cams, stores["human"]))
    assert "cameras differ" in msg and "right_palm_index" in msg and "right_palm_pinky" in msg
    assert "has no right_palm_pinky" in fails(cfg(cams, stores["human"], cameras=["right_palm_pinky"]))
    assert make_loader(cfg(cams, stores["human"], cameras=["right_palm_thumb"])).cameras == ["right_palm_thumb"]

    empty, root = _variant(stores, "no_valid")
    root["data/valid"][:] = False
    assert "has no valid samples" in fails(cfg(empty, stores["human"]))

    assert "is a robot dataset, but the data config lists it as human" in fails(
        DataConfig(datasets=[DatasetSpec(stores["robot"], "human")], num_workers=0))
    assert "out of range" in fails(DataConfig(datasets=[DatasetSpec(stores["robot"], episodes=[0, 5])], num_workers=0))
    assert "not both 0" in fails(DataConfig(datasets=[DatasetSpec(stores["robot"], weight=0.0)], num_workers=0))
