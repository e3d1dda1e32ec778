"""The ingest server's hash worker (trainer/ingest/hashing.py): a child process that hashes each
upload's data file as it is written. It must give the file's true sha256 or nothing (the caller then
reads the file back), never a wrong one. Real child processes, real files, and the real server."""
from __future__ import annotations

import hashlib
import os
import signal
import threading

import pytest

from tests.upload_helpers import LiveServer, config_for, create, patch, raw_files, send, state
from trainer.ingest.hashing import HashWorker

pytest.importorskip("uvicorn", reason="the ingest server needs the server extra: pip install -e '.[server]'")

KEY = "0123456789abcdef0123456789abcdef"


@pytest.fixture
def worker():
    w = HashWorker()
    yield w
    w.close()


def written(path, data: bytes) -> bytes:
    with open(path, "ab") as f:
        f.write(data)
    return data


def test_ranges_fed_in_order_give_the_file_sha256(worker, tmp_path):
    path, data = tmp_path / "a.bin", os.urandom(3_000_000)
    path.write_bytes(b"")
    for start in range(0, len(data), 700_001):  # not a multiple of the child's 1 MiB buffer
        piece = written(path, data[start:start + 700_001])
        assert worker.feed(KEY, path, start, len(piece))
    assert worker.digest(KEY, len(data)) == hashlib.sha256(data).hexdigest()
    assert worker.digest(KEY, len(data)) is None  # asked once, then forgotten


def test_a_gap_a_wrong_length_or_bytes_not_in_the_file_give_no_digest(worker, tmp_path):
    path = tmp_path / "a.bin"
    path.write_bytes(os.urandom(4000))
    worker.feed(KEY, path, 0, 1000)
    worker.feed(KEY, path, 2000, 1000)  # a gap
    assert worker.digest(KEY, 3000) is None
    worker.feed(KEY, path, 0, 4000)
    assert worker.digest(KEY, 3999) is None  # not the length that was fed
    worker.feed(KEY, path, 0, 5000)  # past the end of the file: a short read
    assert worker.digest(KEY, 5000) is None
    assert not worker.feed("f" * 32, path, 100, 100)  # a key must start at byte 0
    assert not worker.feed("e" * 32, tmp_path / "a\nF x 0 1 /etc/passwd", 0, 10)  # a path cannot add a command


def test_restore_goes_back_to_the_last_snapshot(worker, tmp_path):
    path, good = tmp_path / "a.bin", os.urandom(5000)
    path.write_bytes(good[:2000])
    worker.feed(KEY, path, 0, 2000)
    worker.snapshot(KEY)
    written(path, b"damaged bytes the server cut off again")
    worker.feed(KEY, path, 2000, 38)
    assert worker.restore(KEY)
    with open(path, "r+b") as f:
        f.truncate(2000)
    written(path, good[2000:])
    worker.feed(KEY, path, 2000, 3000)
    assert worker.digest(KEY, 5000) == hashlib.sha256(good).hexdigest()


def test_a_killed_child_loses_its_keys_and_a_new_one_takes_the_next_upload(worker, tmp_path):
    path, data = tmp_path / "a.bin", os.urandom(10_000)
    path.write_bytes(data)
    assert worker.feed(KEY, path, 0, 5000)
    os.kill(worker._proc.pid, signal.SIGKILL)
    worker._proc.wait()
    assert not worker.feed(KEY, path, 5000, 5000)
    assert worker.digest(KEY, 10_000) is None
    other = "f" * 32
    assert worker.feed(other, path, 0, 10_000)  # a fresh child
    assert worker.digest(other, 10_000) == hashlib.sha256(data).hexdigest()


def test_forget_does_not_wait_for_a_busy_sender(worker, tmp_path):
    path = tmp_path / "a.bin"
    path.write_bytes(b"x" * 100)
    assert worker.feed(KEY, path, 0, 100)
    with worker._send_lock:  # another thread in the middle of sending (a full pipe, say)
        done = threading.Event()
        threading.Thread(target=lambda: (worker.forget(KEY), done.set()), daemon=True).start()
        assert done.wait(10), "forget() waited for the sender"
    assert worker.digest(KEY, 100) is None  # forgotten all the same


def test_a_writer_that_never_ended_cannot_lend_its_bytes_to_the_next(tmp_path):
    """A chunk written and then abandoned (neither committed nor cut back), and the same range sent
    again with other bytes: the digest must be of the bytes in the file."""
    from tests.upload_helpers import episode_files, metadata
    from trainer.ingest.uploads import ChunkWriter, UploadInfo, UploadTable

    ep = episode_files(tmp_path / "rec" / "s", "rig1-20260101T000000Z-001")
    good = ep.mcap.read_bytes()
    table = UploadTable(tmp_path / "store")
    try:
        up = table.create(UploadInfo.from_request(table.new_id(), len(good), metadata(ep, "mcap"), "rig-1"))
        first = ChunkWriter(up, None, table.hashes)
        damaged = bytearray(good)
        damaged[100] ^= 1
        first.write([bytes(damaged)])
        first.close()  # abandoned: no commit, no rollback
        barrier = tmp_path / "barrier.bin"  # the child answers in order: once this is answered, it
        barrier.write_bytes(b"b")  # has read the damaged bytes, before they are overwritten below
        assert table.hashes.feed("b" * 32, barrier, 0, 1) and table.hashes.digest("b" * 32, 1)
        again = ChunkWriter(up, None, table.hashes)
        again.write([good])
        again.commit()
        again.close()
        assert table.sha256(up) == hashlib.sha256(good).hexdigest()
    finally:
        table.close()


def test_after_close_nothing_is_hashed(tmp_path):
    path = tmp_path / "a.bin"
    path.write_bytes(b"x" * 100)
    w = HashWorker()
    assert w.feed(KEY, path, 0, 100)
    w.close()
    assert not w.feed("f" * 32, path, 0, 100) and w.digest(KEY, 100) is None


# ---- through the server ------------------------------------------------------------------------

def test_an_upload_in_chunks_is_verified_without_reading_it_back(server, ep, tmp_path):
    send(server.port, ep, "manifest")
    assert send(server.port, ep, "mcap", chunk=30_000)["dexwild-episode-state"] == "stored"
    assert raw_files(tmp_path / "store")[0].read_bytes() == ep.mcap.read_bytes()
    assert server.ingest.uploads.read_back == 0


def test_a_discarded_checksum_chunk_does_not_spoil_the_running_hash(server, ep, tmp_path):
    data = ep.mcap.read_bytes()
    send(server.port, ep, "manifest")
    url = create(server.port, ep, "mcap")[1]["location"]
    assert patch(server.port, url, 0, data[:50_000])[0] == 204
    wrong = hashlib.sha256(b"not these bytes").digest()
    assert patch(server.port, url, 50_000, data[50_000:90_000], wrong)[0] == 460  # written, then cut off
    h = patch(server.port, url, 50_000, data[50_000:])[1]
    assert h["dexwild-episode-state"] == "stored"
    assert raw_files(tmp_path / "store")[0].read_bytes() == data
    assert server.ingest.uploads.read_back == 0


def test_a_flipped_byte_is_caught_by_the_worker(server, ep, tmp_path):
    bad = bytearray(ep.mcap.read_bytes())
    bad[1234] ^= 0x40
    send(server.port, ep, "manifest")
    assert send(server.port, ep, "mcap", data=bytes(bad))["dexwild-episode-state"] == "rejected"
    assert "corrupted in transit" in state(server.port, ep.episode_id)["reason"]
    assert server.ingest.uploads.read_back == 0


def test_after_a_restart_the_rest_of_an_upload_is_verified_by_reading_it_back(tmp_path, ep):
    data, store = ep.mcap.read_bytes(), tmp_path / "store"
    with LiveServer(config_for(store)) as s:
        send(s.port, ep, "manifest")
        url = create(s.port, ep, "mcap")[1]["location"]
        assert patch(s.port, url, 0, data[:100_000])[0] == 204
    with LiveServer(config_for(store)) as s:  # the running hash went with the first process
        assert patch(s.port, url, 100_000, data[100_000:])[1]["dexwild-episode-state"] == "stored"
        assert s.ingest.uploads.read_back == 1
    assert raw_files(store)[0].read_bytes() == data
