"""The processing pipeline end to end on simulated episodes: import, track, filter, retarget, align,
write datasets, report; bad files, Ray vs serial, incremental reruns."""
from __future__ import annotations

import os
import shutil
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr

from app.config import load_rig_config
from app.wiring import simulate_rig
from trainer.process.config import ProcessConfig
from trainer.process.runner import process_store
from trainer.store import RawStore
from tests.conftest import CONFIGS


def _simulate(root: Path, config: str, episodes: int, seconds: float, **sim) -> None:
    rig = load_rig_config(CONFIGS / config, root)
    for k, v in sim.items():
        setattr(rig.simulation, k, v)
    simulate_rig(rig, episodes, seconds)


@pytest.fixture(scope="module")
def recorded(processed_store) -> Path:
    """The recorder data folder of the shared store (tests/conftest.py): 2 good human episodes, 1 heavily
    occluded, 2 robot episodes."""
    return processed_store.recorded


@pytest.fixture(scope="module")
def processed(processed_store):
    """The shared store (read-only) with a truncated, an empty and a garbage file, and its summary."""
    return processed_store.store, processed_store.summary


def test_kept_rejected_and_reasons(processed):
    store, summary = processed
    rejected = summary.rejected
    kept = summary.kept
    assert len(kept) == 4, summary.outcomes  # 2 human + 2 robot
    occluded = [eid for eid, r in summary.outcomes.items() if r["stats"].get("tracked_share", {}).get("right", 1) < 0.75]
    assert len(occluded) == 1 and "wrist tracked in only" in rejected[occluded[0]][0]
    for bad in ("trunc-001", "empty-001", "junk-001"):
        assert rejected[bad] and rejected[bad][0].startswith("corrupt or truncated file"), rejected[bad]
    # Rejected episodes stay in the raw store.
    assert len(list((store / "raw").rglob("*.mcap"))) == 8


def test_tracking_and_retargeting_errors_against_truth(processed):
    _, summary = processed
    human = [r for r in summary.outcomes.values() if r["status"] == "kept" and r["stats"]["embodiment"] == "human"]
    assert len(human) == 2
    for r in human:
        tr = r["truth"]["tracking"]["right"]
        # Each frame paired with its own truth despite jittered stamps: (nearly) all are compared.
        assert tr["frames"] >= 0.9 * tr["tracked"] > 0, tr
        assert tr["rot_deg"]["median"] < 1.0 and tr["trans_mm"]["median"] < 3.0, tr
        # Every valid step of the dataset is compared (long tracking gaps make steps invalid).
        compared = r["truth"]["dataset"]["right"]["steps"]
        assert compared == r["stats"]["steps"] - r["stats"]["invalid_steps"] >= 0.8 * r["stats"]["steps"], r["stats"]
        assert r["stats"]["retarget_tip_error_mm"]["right"]["median"] < 20.0


def test_dataset_reads_back_with_the_documented_layout(processed):
    store, summary = processed
    human = zarr.open_group(str(store / "datasets" / "human-right.zarr"), mode="r")
    robot = zarr.open_group(str(store / "datasets" / "robot-right.zarr"), mode="r")
    for root, n_episodes in ((human, 2), (robot, 2)):
        attrs = root.attrs
        assert attrs["format"] == "dexwild-dataset" and attrs["hand"] == "leap_v2" and len(attrs["joint_names"]) == 17
        ends = root["meta"]["episode_ends"][:]
        n = int(ends[-1])
        assert len(ends) == n_episodes == len(attrs["episode_ids"])
        action, state = root["data"]["action"], root["data"]["state"]
        assert action.shape == (n, 26) and state.shape == (n, 3)
        assert root["data"]["ee_pose"].shape == (n, 9) and root["data"]["hand_joints"].shape == (n, 17)
        valid = root["data"]["valid"][:]
        assert valid.mean() > 0.85  # invalid: no palm frame in tolerance, or inside a long tracking gap
        t = root["data"]["t_ns"][:]
        assert np.all(np.diff(t[: ends[0]]) == pytest.approx(1e9 / 30, abs=1))
        norm = attrs["normalization"]
        assert len(norm["action"]["mean"]) == 26 and len(norm["state"]["std"]) == 3
        for cam in attrs["cameras"]:
            offsets = root["images"][cam]["offsets"][:]
            assert len(offsets) == n + 1
            i = int(np.flatnonzero(valid)[n // 2])
            jpeg = root["images"][cam]["data"][int(offsets[i]) : int(offsets[i + 1])]
            img = cv2.imdecode(np.asarray(jpeg, np.uint8), cv2.IMREAD_COLOR)
            assert img.shape == (224, 224, 3)
        # Robot joints come from the robot stream, within the hand's limits.
    joints = robot["data"]["hand_joints"][:]
    assert np.ptp(joints, axis=0).max() > 0.1
    assert summary.report.exists() and "Processing report" in summary.report.read_text()
    assert (summary.report.parent / "tracked_share.png").exists()


def test_rerun_is_incremental(processed, tmp_path):
    shared, first = processed
    store = tmp_path / "store"
    shutil.copytree(shared, store)  # a rerun rewrites the report: not in the shared store
    again = process_store(store, ProcessConfig(), workers=0, progress=False)
    assert again.processed == 0 and again.skipped == len(first.outcomes)
    assert again.kept == first.kept


def test_two_ray_workers_equal_the_serial_run(processed, tmp_path):
    store, _ = processed
    other = tmp_path / "store2"
    shutil.copytree(store / "raw", other / "raw")
    summary = process_store(other, ProcessConfig(), workers=2, progress=False)
    assert summary.processed == 8
    for name in ("human-right.zarr", "robot-right.zarr"):
        a = zarr.open_group(str(store / "datasets" / name), mode="r")
        b = zarr.open_group(str(other / "datasets" / name), mode="r")
        for key in ("action", "state", "ee_pose", "hand_joints", "valid", "t_ns"):
            np.testing.assert_array_equal(a["data"][key][:], b["data"][key][:])
        for cam in a.attrs["cameras"]:
            np.testing.assert_array_equal(a["images"][cam]["data"][:], b["images"][cam]["data"][:])


def test_a_worker_that_dies_on_one_episode_rejects_only_that_one(processed, tmp_path):
    """A Ray worker killed by the OS (a segfault, the OOM killer) on one episode: that episode is
    rejected with the reason for this run, uncached (the next run tries it again), the others are
    processed; before, the run raised and no dataset was built."""
    from trainer.process.runner import _run_parallel, _cached, run_one

    store, serial = processed
    episodes = [e for e in RawStore(store).episodes() if serial.outcomes[e.episode_id]["status"] == "kept"][:2]
    victim = episodes[1].episode_id

    def dies_on_victim(path, episode_id, *rest):
        if episode_id == victim:
            os.kill(os.getpid(), signal.SIGKILL)
        return run_one(path, episode_id, *rest)

    work = tmp_path / "work"
    work.mkdir()
    results = {r["episode_id"]: r for r in _run_parallel(episodes, ProcessConfig(), work, 2, None, lambda: None,
                                                         task_fn=dies_on_victim)}
    assert set(results) == {e.episode_id for e in episodes}
    assert results[victim]["status"] == "rejected" and "processing crashed" in results[victim]["reasons"][0]
    assert all(r["status"] == "kept" for eid, r in results.items() if eid != victim), results
    assert _cached(work, episodes[1]) is None  # tried again next run
    assert _cached(work, episodes[0]) is not None


def test_import_verifies_checksums_and_is_idempotent(recorded, tmp_path):
    data = tmp_path / "rec"
    shutil.copytree(recorded, data)
    victim = sorted(data.glob("*/*.mcap"))[0]
    raw = bytearray(victim.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    victim.write_bytes(bytes(raw))
    store = RawStore(tmp_path / "store")
    report = store.import_recorder_data(data)
    assert len(report.imported) == 4 and list(report.failed) == [victim.name]
    assert "does not match its manifest" in report.failed[victim.name]
    again = store.import_recorder_data(data)
    assert not again.imported and len(again.already_there) == 4


def test_bimanual_dataset_has_both_hands_and_the_inter_hand_pose(tmp_path):
    _simulate(tmp_path / "rec", "sim-bimanual.yaml", 1, 4.0)
    store = tmp_path / "store"
    RawStore(store).import_recorder_data(tmp_path / "rec")
    summary = process_store(store, ProcessConfig(), workers=0, progress=False)
    assert len(summary.kept) == 1, summary.rejected
    root = zarr.open_group(str(store / "datasets" / "human-bimanual.zarr"), mode="r")
    n = int(root["meta"]["episode_ends"][-1])
    assert root.attrs["sides"] == ["left", "right"] and root.attrs["history"] == 3
    assert root["data"]["action"].shape == (n, 52) and root["data"]["state"].shape == (n, 27)
    assert sorted(root.attrs["cameras"]) == ["left_palm_pinky", "left_palm_thumb", "right_palm_pinky", "right_palm_thumb"]
    ee = root["data"]["ee_pose"][:]
    state = root["data"]["state"][:]
    # The last 9 state values are the right wrist in the left wrist's frame: its distance matches.
    dist = np.linalg.norm(ee[:, 9:12] - ee[:, 0:3], axis=1)
    np.testing.assert_allclose(np.linalg.norm(state[:, -9:-6], axis=1), dist, rtol=1e-4, atol=1e-5)


def test_a_recovered_episode_is_processed_like_any_other(tmp_path):
    from recorder.recovery import recover_all
    from recorder.store import EpisodeStore

    rec = tmp_path / "rec"
    _simulate(rec, "sim-single.yaml", 1, 5.0)
    [episode] = rec.glob("*/*.mcap")
    data = episode.read_bytes()
    partial = episode.with_name(episode.name + ".partial")
    partial.write_bytes(data[: int(len(data) * 0.8)])  # a crash: no summary, the last chunks lost
    episode.unlink()
    episode.with_suffix(".json").unlink()
    [result] = recover_all(EpisodeStore(rec))
    assert result.recovered is not None
    store = tmp_path / "store"
    assert len(RawStore(store).import_recorder_data(rec).imported) == 1
    summary = process_store(store, ProcessConfig(), workers=0, progress=False)
    assert len(summary.kept) == 1, summary.rejected
    [raw] = RawStore(store).episodes()
    assert raw.manifest.status == "recovered"
