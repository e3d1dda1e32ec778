"""`dexwild export lerobot`: the export loads in LeRobot itself with the same frames and values.

LeRobot (0.4.4, whose torch pin conflicts with ours) runs from the isolated folder that
tools/lerobot-env.sh builds under .venv/ (cached; `make test` builds it first), in a subprocess on
the project venv's torch, through `LeRobotDataset(repo_id, root=...)` and its default video
backend (torchcodec). The exporter itself needs the lerobot-export extra in the venv.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from tests.conftest import REPO

for _module in ("pyarrow", "pandas", "av"):
    pytest.importorskip(_module, reason="the lerobot-export extra is not installed (make lerobot-env, or "
                                        "pip install -e '.[lerobot-export]')")

from app.cli import main as cli  # noqa: E402
from trainer.data.augment import decode_jpeg  # noqa: E402
from trainer.data.replay import ReplayBuffer  # noqa: E402
from trainer.export.lerobot import ExportConfig, export_lerobot  # noqa: E402

VECTORS = {"observation.state": "state", "action": "action", "observation.ee_pose": "ee_pose",
           "observation.hand_joints": "hand_joints"}

# Runs inside the isolated LeRobot: loads each export and saves what LeRobot hands a training loop.
LOADER = r'''
import json, sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

for repo_id, root, out, frames in json.loads(sys.argv[1]):
    ds = LeRobotDataset(repo_id, root=root)
    rows = ds.hf_dataset[:]  # the rows __getitem__ hands out, all at once (no video)
    arrays = {k: np.stack([x.numpy() for x in v]) for k, v in rows.items()}
    picked = range(len(ds)) if frames == "all" else frames
    items = [ds[i] for i in picked]  # __getitem__ with its video decoding
    for k in ds.meta.video_keys:  # float [0, 1] CHW -> uint8 HWC, to compare with the JPEGs
        arrays[k] = np.round(np.stack([it[k].numpy() for it in items]).transpose(0, 2, 3, 1) * 255).astype(np.uint8)
    arrays["picked"] = np.asarray(list(picked))
    arrays["item_action"] = np.stack([it["action"].numpy() for it in items])
    np.savez(out, **{k.replace(".", "__"): v for k, v in arrays.items()})
    tasks = [ds.meta.tasks.iloc[int(t)].name for t in arrays["task_index"]]
    eps = ds.meta.episodes
    meta = {"num_frames": ds.num_frames, "num_episodes": ds.num_episodes, "fps": ds.fps,
            "backend": ds.video_backend, "video_keys": ds.meta.video_keys,
            "features": {k: {"dtype": f["dtype"], "shape": list(f["shape"]), "names": f["names"]}
                         for k, f in ds.features.items()},
            "tasks": tasks, "item_tasks": [it["task"] for it in items], "task_table": list(ds.meta.tasks.index),
            "episodes": [{"from": int(e["dataset_from_index"]), "to": int(e["dataset_to_index"]),
                          "length": int(e["length"]), "tasks": list(e["tasks"])} for e in eps],
            "video_files": sorted({str(ds.meta.get_video_file_path(i, k)) for i in range(ds.num_episodes)
                                   for k in ds.meta.video_keys}),
            "stats_keys": sorted(ds.meta.stats), "action_mean": ds.meta.stats["action"]["mean"].tolist()}
    with open(out + ".json", "w") as f:
        json.dump(meta, f)
'''


@pytest.fixture(scope="module")
def lerobot_env() -> Path:
    """The isolated LeRobot folder (built once, then cached by tools/lerobot-env.sh)."""
    target = REPO / ".venv" / "lerobot-env"
    run = subprocess.run(["bash", str(REPO / "tools" / "lerobot-env.sh"), sys.executable, str(target)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, f"tools/lerobot-env.sh failed:\n{run.stderr[-3000:]}"
    return target


@pytest.fixture(scope="module")
def loaded(lerobot_env: Path, cotraining_datasets: dict[str, Path], tmp_path_factory) -> dict:
    """The robot dataset exported twice, both loaded by LeRobot: through the CLI with the defaults,
    and, from a copy with one step made invalid (no JPEG, as a step without a palm frame), with file
    limits so small that every episode gets its own parquet and mp4 files."""
    tmp = tmp_path_factory.mktemp("lerobot")
    dataset = cotraining_datasets["robot"]
    (tmp / "default").mkdir()  # an empty folder is taken
    assert cli(["export", "lerobot", "--dataset", str(dataset), "--out", str(tmp / "default")]) == 0
    rb = ReplayBuffer(dataset)
    ends = rb.episode_ends.tolist()
    holes, hole = tmp / "holes.zarr", ends[0] + 10  # a step inside the second episode
    shutil.copytree(dataset, holes)
    group = zarr.open_group(str(holes), mode="r+")
    group["data/valid"][hole] = False
    for cam in rb.cameras:  # step `hole` gets no bytes; the next one starts where it did
        group[f"images/{cam}/offsets"][hole + 1] = group[f"images/{cam}/offsets"][hole]
    export_lerobot(ExportConfig(dataset=holes, out=tmp / "split", repo_id="dexwild/split",
                                data_file_mb=1e-6, video_file_mb=1e-6))
    # Every frame of one through __getitem__; of the other, each episode's first and last two
    # (where a file ends and the next begins) and the invalid step with its neighbours.
    edges = sorted({i for a, b in zip([0] + ends[:-1], ends) for i in (a, a + 1, b - 2, b - 1)}
                   | {hole - 1, hole, hole + 1})
    jobs = [("dexwild/robot-right", str(tmp / "default"), str(tmp / "default.npz"), "all"),
            ("dexwild/split", str(tmp / "split"), str(tmp / "split.npz"), edges)]
    site = lerobot_env / "site"
    env = {**os.environ, "PYTHONPATH": str(site), "HF_HOME": str(tmp / "hf"), "HF_HUB_OFFLINE": "1",
           "LD_LIBRARY_PATH": os.pathsep.join([str(lerobot_env / "ffmpeg"), str(site / "av.libs"),
                                               os.environ.get("LD_LIBRARY_PATH", "")])}
    run = subprocess.run([sys.executable, "-c", LOADER, json.dumps(jobs)], env=env, cwd=tmp,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, f"LeRobot could not load the export:\n{run.stderr[-4000:]}"
    out = {}
    for name, _, npz, _ in jobs:
        with np.load(npz) as z:
            arrays = {k.replace("__", "."): z[k] for k in z.files}
        out[name] = {"arrays": arrays, "meta": json.loads(Path(npz + ".json").read_text())}
    return {"datasets": {"dexwild/robot-right": dataset, "dexwild/split": holes}, "exports": out}


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


@pytest.mark.parametrize("name", ["dexwild/robot-right", "dexwild/split"])
def test_lerobot_loads_the_same_frames_episodes_and_values(loaded: dict, name: str) -> None:
    rb = ReplayBuffer(loaded["datasets"][name])
    got, meta = loaded["exports"][name]["arrays"], loaded["exports"][name]["meta"]
    assert meta["backend"] == "torchcodec"
    assert meta["num_frames"] == rb.n_steps and meta["num_episodes"] == rb.n_episodes
    assert meta["fps"] == int(rb.attrs["policy_hz"])
    ends = rb.episode_ends.tolist()
    assert [(e["from"], e["to"]) for e in meta["episodes"]] == list(zip([0] + ends[:-1], ends))
    # The vectors exactly, step for step, in dataset order.
    for key, z in VECTORS.items():
        np.testing.assert_array_equal(got[key], rb.array(z), err_msg=key)
    np.testing.assert_array_equal(got["valid"], rb.array("valid"))
    np.testing.assert_array_equal(got["t_ns"], rb.array("t_ns"))
    np.testing.assert_array_equal(got["index"], np.arange(rb.n_steps))
    np.testing.assert_array_equal(got["episode_index"], rb.episode_of(np.arange(rb.n_steps)))
    starts = np.array([0] + ends[:-1])[got["episode_index"]]
    np.testing.assert_array_equal(got["frame_index"], np.arange(rb.n_steps) - starts)
    np.testing.assert_allclose(got["timestamp"], got["frame_index"] / meta["fps"], atol=1e-6)
    assert meta["tasks"] == [rb.attrs["tasks"][e] for e in got["episode_index"]]
    picked = got["picked"]
    assert name != "dexwild/robot-right" or picked.tolist() == list(range(rb.n_steps))  # every frame
    assert meta["item_tasks"] == [meta["tasks"][i] for i in picked]
    np.testing.assert_array_equal(got["item_action"], rb.array("action")[picked])
    assert meta["task_table"] == sorted(set(rb.attrs["tasks"]), key=rb.attrs["tasks"].index)
    # The palm frames LeRobot decodes close to their JPEGs after video compression.
    valid = rb.array("valid")
    for cam in rb.cameras:
        frames = got[f"observation.images.{cam}"]
        assert frames.shape == (len(picked), rb.image_size, rb.image_size, 3)
        psnr = [_psnr(f, decode_jpeg(rb.image_array(cam, i))) for f, i in zip(frames, picked) if valid[i]]
        assert len(psnr) == int(valid[picked].sum()) > 0
        assert min(psnr) > 30, f"{cam}: worst frame {min(psnr):.1f} dB"
        for f, i in zip(frames, picked):
            if not len(rb.image_array(cam, i)):
                assert not valid[i] and f.mean() < 2, f"{cam} step {i}: no JPEG, so a black frame"
    assert name == "dexwild/robot-right" or not valid.all()  # the copy has its invalid step


def test_lerobot_sees_our_features_stats_and_files(loaded: dict) -> None:
    rb = ReplayBuffer(loaded["datasets"]["dexwild/robot-right"])
    meta = loaded["exports"]["dexwild/robot-right"]["meta"]
    f = meta["features"]
    for key, z in VECTORS.items():
        width = rb.array(z).shape[1]
        assert f[key]["dtype"] == "float32" and f[key]["shape"] == [width] and len(f[key]["names"]) == width
    assert f["action"]["names"][:3] == ["right_ee_dpos_x", "right_ee_dpos_y", "right_ee_dpos_z"]
    assert f["observation.hand_joints"]["names"] == [f"right_{j}" for j in rb.attrs["joint_names"]]
    assert meta["video_keys"] == [f"observation.images.{c}" for c in rb.cameras]
    for key in meta["video_keys"]:
        assert f[key] == {"dtype": "video", "shape": [rb.image_size, rb.image_size, 3],
                          "names": ["height", "width", "channels"]}
    assert set(meta["stats_keys"]) >= set(VECTORS) | set(meta["video_keys"])
    np.testing.assert_allclose(meta["action_mean"], rb.array("action").mean(axis=0), rtol=1e-5, atol=1e-6)
    # One file per camera by default; with tiny limits, one per episode and camera.
    assert len(meta["video_files"]) == len(rb.cameras)
    split = loaded["exports"]["dexwild/split"]["meta"]
    assert len(split["video_files"]) == len(rb.cameras) * rb.n_episodes


def test_bad_input_is_one_clear_line_and_touches_nothing(cotraining_datasets, tmp_path, capsys) -> None:
    dataset = cotraining_datasets["robot"]

    def fails(*args: str) -> str:
        assert cli(["export", "lerobot", *args]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        return err

    assert "dataset not found" in fails("--dataset", str(tmp_path / "nope.zarr"), "--out", str(tmp_path / "a"))
    (tmp_path / "empty.zarr").mkdir()
    assert "not a dexwild dataset" in fails("--dataset", str(tmp_path / "empty.zarr"), "--out", str(tmp_path / "a"))
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    assert "not empty" in fails("--dataset", str(dataset), "--out", str(busy))
    assert [p.name for p in busy.iterdir()] == ["keep.txt"] and (busy / "keep.txt").read_text() == "mine"
    assert "inside the dataset" in fails("--dataset", str(dataset), "--out", str(dataset / "lerobot"))
    assert "policy_hz" in fails("--dataset", str(dataset), "--out", str(tmp_path / "b"), "--fps", "15")
    # A dataset that breaks half-way (a JPEG damaged in a copy): no export and no leftovers.
    broken = tmp_path / "broken.zarr"
    shutil.copytree(dataset, broken)
    rb = ReplayBuffer(broken)
    cam, step = rb.cameras[0], rb.n_steps - 5
    start = int(zarr.open_group(str(broken), mode="r")[f"images/{cam}/offsets"][step])
    chunk = int(json.loads((broken / "images" / cam / "data" / "zarr.json").read_text())
                ["chunk_grid"]["configuration"]["chunk_shape"][0])
    with open(broken / "images" / cam / "data" / "c" / str(start // chunk), "r+b") as fh:
        fh.seek(start % chunk)
        fh.write(b"\x00" * 64)  # no JPEG start marker any more
    assert "does not decode" in fails("--dataset", str(broken), "--out", str(tmp_path / "c"))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists() and not (tmp_path / "c").exists()
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]
