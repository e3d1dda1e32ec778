"""Crash recovery on real partial files cut at many points; nothing is ever deleted on error."""
from __future__ import annotations

import hashlib

import cv2
import numpy as np

from devices.samples import JpegImage, Pose
from recorder.format.manifest import read_manifest
from recorder.format.metadata import EpisodeMeta
from recorder.format.reader import EpisodeReader
from recorder.format.writer import EpisodeFileWriter
from recorder.recovery import recover_all
from recorder.store import EpisodeStore
from tests.conftest import official_summary

META = EpisodeMeta(episode_id="rig-20260101T000000Z-001", embodiment="human", sides=("right",), task="pour", start_unix_ns=10**9)


def _write_partial(path, chunks=6, per_chunk=20, rng=None):
    """A partial like a killed recorder leaves: header, episode record, complete chunks, no summary."""
    rng = rng or np.random.default_rng(0)
    img = cv2.imencode(".jpg", rng.integers(0, 255, (60, 80, 3), dtype=np.uint8))[1].tobytes()
    w = EpisodeFileWriter(path, META, chunk_seconds=1.0, fsync_seconds=1.0)
    t = 10**9
    for c in range(chunks):
        for i in range(per_chunk):
            t += 10_000_000
            w.write("/right/palm/thumb/image", JpegImage(img, "f"), t, t - 1000)
            w.write("/right/robot/ee_pose", Pose(np.full(3, float(i)), np.array([0, 0, 0, 1.0]), "b"), t, t)
        w.tick(now_mono_ns=10**18 + c * 2 * 10**9)  # closes the chunk, as the recorder does every chunk_seconds
    w.abandon()
    return chunks * per_chunk * 2


def test_killed_partial_is_recovered_indexed_and_marked(tmp_path):
    store = EpisodeStore(tmp_path)
    partial = store.session_dir("s1") / "rig-20260101T000000Z-001.mcap.partial"
    written = _write_partial(partial)
    [res] = recover_all(store)
    assert res.recovered is not None and res.messages == written
    assert not partial.exists()
    topics, metadata, summary = official_summary(res.recovered)  # indexed: has a summary
    assert sum(topics.values()) == written and metadata["episode"]["episode_id"] == META.episode_id
    m = read_manifest(tmp_path / "s1" / "rig-20260101T000000Z-001.json")
    assert m.status == "recovered" and m.sha256 == hashlib.sha256(res.recovered.read_bytes()).hexdigest()
    assert m.topics["/right/palm/thumb/image"]["count"] == written // 2


def test_cut_anywhere_recovers_a_prefix_or_moves_aside(tmp_path, rng):
    src = tmp_path / "full.partial"
    written = _write_partial(src, rng=rng)
    data = src.read_bytes()
    for k, cut in enumerate(sorted(rng.integers(1, len(data), 25))):
        root = tmp_path / f"r{k}"
        store = EpisodeStore(root)
        partial = store.session_dir("s") / "rig-20260101T000000Z-001.mcap.partial"
        partial.write_bytes(data[:cut])
        [res] = recover_all(store)
        if res.recovered is None:  # cut inside the header/episode record or the first chunk
            moved = list((root / "quarantine" / "s").glob("*.partial"))
            assert len(moved) == 1 and moved[0].read_bytes() == data[:cut]
            assert (moved[0].parent / (moved[0].name + ".reason.txt")).read_text().startswith("not recoverable")
            continue
        with EpisodeReader(res.recovered) as r:
            poses = [m.payload.position[0] for m in r.messages(["/right/robot/ee_pose"])]
        # A prefix of what was written: whole chunks, in order, nothing invented.
        assert 0 < res.messages <= written and res.messages % 40 == 0
        assert poses == [float(i) for _ in range(res.messages // 40) for i in range(20)]


def test_garbage_partial_is_moved_aside_with_reason(tmp_path):
    store = EpisodeStore(tmp_path)
    partial = store.session_dir("s") / "x-001.mcap.partial"
    partial.write_bytes(b"\x00garbage" * 100)
    [res] = recover_all(store)
    assert res.recovered is None and "no episode metadata" in res.reason
    kept = tmp_path / "quarantine" / "s" / "x-001.mcap.partial"
    assert kept.read_bytes() == b"\x00garbage" * 100


def test_leftover_of_an_interrupted_recovery_is_redone(tmp_path):
    store = EpisodeStore(tmp_path)
    partial = store.session_dir("s") / "rig-20260101T000000Z-001.mcap.partial"
    written = _write_partial(partial)
    (partial.parent / "rig-20260101T000000Z-001.mcap.recovering").write_bytes(b"half")
    [res] = recover_all(store)
    assert res.messages == written and not list(partial.parent.glob("*.recovering"))


def test_episode_without_manifest_gets_one(tmp_path):
    store = EpisodeStore(tmp_path)
    path = store.session_dir("s") / "rig-20260101T000000Z-001.mcap"
    w = EpisodeFileWriter(path, META)
    w.write("/right/robot/ee_pose", Pose(np.zeros(3), np.array([0, 0, 0, 1.0]), "b"), 2 * 10**9, 2 * 10**9)
    w.finish(1.0)
    [res] = recover_all(store)
    m = read_manifest(path.with_suffix(".json"))
    assert m.status == "complete" and m.topics["/right/robot/ee_pose"]["count"] == 1
    assert m.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
