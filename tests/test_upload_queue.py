"""The uploader's durable queue (uploader/queue.py) over a real data root of real MCAP episodes, written
by contract's writer and finished as the recorder finishes them."""
from __future__ import annotations

import json
import sqlite3
import time

import pytest

from recorder.store import EpisodeStore
from tests.upload_helpers import SESSION
from tests.upload_helpers import recorded_episode as make_episode
from uploader.queue import QueueError, UploadQueue


def test_scan_queues_finished_episodes_never_partials_or_trash(tmp_path):
    root = tmp_path / "data"
    a, b, c = (make_episode(root, i, 100_000) for i in (1, 2, 3))
    (root / SESSION / "rig-20260101T000000Z-009.mcap.partial").write_bytes(b"being recorded")
    EpisodeStore(root).trash(c)
    q = UploadQueue(root)
    report = q.scan()
    assert sorted(report.added) == [a, b] and not report.problems
    assert [e.episode_id for e in q.entries()] == [a, b]
    assert q.entries()[0].mcap_path(root) == root / SESSION / f"{a}.mcap"
    assert q.get(c) is None  # trashed before it was seen: nothing to send, nothing remembered
    # trashed while queued (nothing sent): never sent; trashed after sending: a deletion is queued
    q.update(b, state="verified", verified_unix=time.time())
    EpisodeStore(root).trash(a)
    EpisodeStore(root).trash(b)
    report = q.scan()
    assert report.trashed == [a] and report.deletions == [b]
    assert q.get(a).state == "trashed" and q.get(b).state == "delete_queued"
    assert q.get(b).mcap_path(root) == root / "trash" / SESSION / f"{b}.mcap"
    # restored: back to what it was
    EpisodeStore(root).restore(a)
    EpisodeStore(root).restore(b)
    assert sorted(q.scan().restored) == [a, b]
    assert q.get(a).state == "queued" and q.get(b).state == "verified"


def test_queue_keeps_urls_and_offsets_across_a_reopen(tmp_path):
    root = tmp_path / "data"
    eid = make_episode(root, 1, 100_000)
    q = UploadQueue(root)
    q.scan()
    q.update(eid, state="uploading", manifest_url="http://h/files/1", mcap_url="http://h/files/2", bytes_confirmed=4096)
    q.failed_attempt(eid, "no network", time.time() + 60)
    q.close()
    q = UploadQueue(root)
    e = q.get(eid)
    assert (e.state, e.manifest_url, e.mcap_url, e.bytes_confirmed, e.attempts, e.last_error) == \
        ("uploading", "http://h/files/1", "http://h/files/2", 4096, 1, "no network")
    assert q.next_upload() is None  # its next attempt is not due
    assert q.next_upload(time.time() + 61).episode_id == eid
    mode = sqlite3.connect(root / "upload-queue.sqlite").execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"


def test_hostile_names_in_manifests_are_refused(tmp_path):
    root = tmp_path / "data"
    eid = make_episode(root, 1, 50_000)
    mf = root / SESSION / f"{eid}.json"
    data = json.loads(mf.read_text())
    (root / SESSION / "evil.json").write_text(json.dumps(data | {"episode_id": "../../etc/passwd"}))
    (root / SESSION / "other.json").write_text(json.dumps(data | {"episode_id": "other"}))  # names eid's file
    outside = tmp_path / "secret.mcap"
    outside.write_bytes(b"not yours")
    (root / "s2").mkdir()
    (root / "s2" / "linked.mcap").symlink_to(outside)
    (root / "s2" / "linked.json").write_text(json.dumps(data | {"episode_id": "linked", "file": "linked.mcap"}))
    q = UploadQueue(root)
    report = q.scan()
    assert report.added == [eid]
    text = " | ".join(report.problems)
    assert "evil.json" in text and "not a safe name" in text
    assert "other.json" in text and "expected other.json and other.mcap" in text
    assert "linked.json" in text and "outside" in text
    assert all("\n" not in p for p in report.problems)


def test_damaged_queue_file_is_one_line_saying_what_to_do(tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    (root / "upload-queue.sqlite").write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(QueueError, match="move it aside") as info:
        UploadQueue(root)
    assert "\n" not in str(info.value)
