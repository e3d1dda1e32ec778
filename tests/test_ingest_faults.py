"""The ingest server (trainer/ingest, docs/UPLOAD.md) when things go wrong: connections cut or stalled
mid-chunk, the server process SIGKILLed mid-upload, a full disk, a file size limit, stale uploads.
Real uvicorn on loopback, real processes killed, a real tmpfs where root may mount one."""
from __future__ import annotations

import base64
import hashlib
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO
from tests.upload_helpers import (TOKEN, LiveServer, call, config_for, create, metadata, patch, raw_files, resume, send,
                                  settled, state, wait_until)
from tests.upload_helpers import episode_files as make_episode
from trainer.ingest.tokens import token_hash
from trainer.store import RawStore

pytest.importorskip("uvicorn", reason="the ingest server needs the server extra: pip install -e '.[server]'")


# ---- cut connections, a killed server ----------------------------------------------------------

def raw_patch(port: int, url: str, offset: int, length: int, data: bytes, checksum: bytes | None = None) -> socket.socket:
    """A PATCH announcing `length` body bytes of which only `data` is sent; the socket stays open."""
    s = socket.create_connection(("127.0.0.1", port), timeout=30)
    head = (f"PATCH {url} HTTP/1.1\r\nHost: 127.0.0.1\r\nTus-Resumable: 1.0.0\r\nAuthorization: Bearer {TOKEN}\r\n"
            f"Content-Type: application/offset+octet-stream\r\nUpload-Offset: {offset}\r\nContent-Length: {length}\r\n")
    if checksum is not None:
        head += f"Upload-Checksum: sha256 {base64.b64encode(checksum).decode()}\r\n"
    s.sendall((head + "\r\n").encode() + data)
    return s


def test_a_connection_dropped_mid_chunk_leaves_a_durable_prefix_and_resumes(server, ep, tmp_path):
    data = ep.mcap.read_bytes()
    send(server.port, ep, "manifest")
    url = create(server.port, ep, "mcap")[1]["location"]
    upload = server.ingest.uploads.get(url.rsplit("/", 1)[1])
    # Without a checksum: bytes that arrived in order may be kept, and are exactly the file's prefix.
    raw_patch(server.port, url, 0, len(data), data[:120_000]).close()
    wait_until(lambda: settled(upload), "the cut PATCH to end")
    offset = int(call(server.port, "HEAD", url)[1]["upload-offset"])
    assert 0 <= offset <= 120_000
    assert upload.data_path.read_bytes() == data[:offset]
    # With a checksum: a chunk cut off cannot be verified, so none of it counts.
    rest = data[offset:]
    raw_patch(server.port, url, offset, len(rest), rest[:50_000], hashlib.sha256(rest).digest()).close()
    wait_until(lambda: settled(upload) and not upload.pending_path.exists(), "the cut checksum PATCH to end")
    assert call(server.port, "HEAD", url)[1]["upload-offset"] == str(offset)
    assert upload.data_path.stat().st_size == offset
    assert resume(server.port, url, data)["dexwild-episode-state"] == "stored"
    assert raw_files(tmp_path / "store")[0].read_bytes() == data


def test_a_newer_patch_takes_over_from_a_hanging_one(server, ep, tmp_path):
    data = ep.mcap.read_bytes()
    send(server.port, ep, "manifest")
    url = create(server.port, ep, "mcap")[1]["location"]
    upload = server.ingest.uploads.get(url.rsplit("/", 1)[1])
    hanging = raw_patch(server.port, url, 0, len(data), data[:80_000])  # the client's old connection, half-open
    wait_until(lambda: upload.write_lock is not None and upload.write_lock.locked(), "the first PATCH to start")
    status, h, _ = patch(server.port, url, 0, data)  # the client, reconnected, resumes from what it knew
    if status == 409:  # the old one was told to stop and kept its bytes: resume from there
        assert upload.data_path.read_bytes() == data[:int(h["upload-offset"])]
        h = resume(server.port, url, data)
    assert h["dexwild-episode-state"] == "stored"
    assert raw_files(tmp_path / "store")[0].read_bytes() == data
    hanging.close()


def test_a_patch_that_stalls_is_ended_and_keeps_what_arrived(tmp_path, ep):
    with LiveServer(config_for(tmp_path / "store", body_idle_timeout_s=0.3)) as s:
        data = ep.mcap.read_bytes()
        url = create(s.port, ep, "mcap")[1]["location"]
        upload = s.ingest.uploads.get(url.rsplit("/", 1)[1])
        stalled = raw_patch(s.port, url, 0, len(data), data[:100_000])
        wait_until(lambda: upload.write_lock is not None and upload.write_lock.locked(), "the PATCH to start")
        wait_until(lambda: settled(upload), "the idle timeout to end the PATCH")
        assert stalled.recv(200).startswith(b"HTTP/1.1 408")
        assert upload.data_path.read_bytes() == data[:upload.durable_offset]
        stalled.close()


class ProcServer:
    """`python -m app.serve` in its own process, so that it can be SIGKILLed."""

    def __init__(self, root: Path, store: Path, preexec=None) -> None:
        self.root, self.store, self.preexec = root, store, preexec
        self.proc: subprocess.Popen | None = None
        self.port = 0

    def start(self) -> ProcServer:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        cfg = self.root / "server.yaml"
        cfg.write_text(f"store: {self.store}\nport: {self.port}\nmin_free_bytes: 0\n"
                       f"tokens:\n  - {{device: rig-1, sha256: {token_hash(TOKEN)}}}\n", encoding="utf-8")
        log = open(self.root / "server.log", "ab")
        self.proc = subprocess.Popen([sys.executable, "-m", "app.serve", "--config", str(cfg)], cwd=REPO,
                                     stdout=log, stderr=subprocess.STDOUT, preexec_fn=self.preexec)
        log.close()

        def up() -> bool:
            assert self.proc.poll() is None, (self.root / "server.log").read_text()
            try:
                return call(self.port, "OPTIONS", "/files/", token=None)[0] == 204
            except OSError:
                return False
        wait_until(up, "the server process to answer", timeout=60)
        return self

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()


def test_a_server_killed_mid_upload_resumes_to_the_correct_file(tmp_path):
    store = tmp_path / "store"
    ep = make_episode(tmp_path / "rec", "rig1-20260101T000000Z-007", size=5_000_000)
    data = ep.mcap.read_bytes()
    server = ProcServer(tmp_path, store).start()
    try:
        send(server.port, ep, "manifest")
        url = create(server.port, ep, "mcap")[1]["location"]
        data_file = store / "uploads" / (url.rsplit("/", 1)[1] + ".bin")
        assert patch(server.port, url, 0, data[:100_000])[0] == 204
        # Killed while a chunk without checksum streams in: what it wrote is a prefix, kept.
        cut = raw_patch(server.port, url, 100_000, len(data) - 100_000, data[100_000:2_300_000])
        wait_until(lambda: data_file.stat().st_size > 1_100_000, "the server to write part of the chunk")
        server.kill()
        cut.close()
        server.start()
        offset = int(call(server.port, "HEAD", url)[1]["upload-offset"])
        assert 1_100_000 < offset <= 2_300_000 and data_file.read_bytes() == data[:offset]
        # Killed while a chunk with a checksum streams in: its unverified bytes are cut off at start.
        cut = raw_patch(server.port, url, offset, len(data) - offset, data[offset:offset + 1_600_000],
                        hashlib.sha256(data[offset:]).digest())
        wait_until(lambda: data_file.stat().st_size > offset, "the server to write unverified bytes")
        server.kill()
        cut.close()
        server.start()
        assert call(server.port, "HEAD", url)[1]["upload-offset"] == str(offset)
        assert data_file.stat().st_size == offset
        assert resume(server.port, url, data)["dexwild-episode-state"] == "stored"
        stored, = raw_files(store)
        assert stored.read_bytes() == data  # not longer, not shorter, not different
    finally:
        server.stop()


def test_a_server_killed_before_storing_complete_uploads_stores_them_at_start(tmp_path, ep):
    """The state a kill leaves after the last byte was durable but before the episode was stored:
    made here with the upload table itself, as the killed server would have left it."""
    from trainer.ingest.uploads import ChunkWriter, UploadInfo, UploadTable

    store = tmp_path / "store"
    table = UploadTable(store)
    for role, f in (("manifest", ep.json), ("mcap", ep.mcap)):
        info = UploadInfo.from_request(table.new_id(), f.stat().st_size, metadata(ep, role), "rig-1")
        w = ChunkWriter(table.create(info), None, table.hashes)
        w.write([f.read_bytes()])
        w.commit()
        w.close()
    table.close()
    with LiveServer(config_for(store)) as s:
        assert state(s.port, ep.episode_id)["state"] == "stored"
        assert raw_files(store)[0].read_bytes() == ep.mcap.read_bytes()
        assert [j.kind for j in s.ingest.db.jobs()] == ["process"] and s.ingest.uploads.all() == []


def test_episodes_put_in_the_store_beside_the_server_are_recorded_at_start(tmp_path, ep):
    store = tmp_path / "store"
    RawStore(store).import_recorder_data(tmp_path / "rec")  # `dexwild store import`
    with LiveServer(config_for(store)) as s:
        assert state(s.port, ep.episode_id)["state"] == "stored"
        assert create(s.port, ep, "mcap")[0] == 200  # so the uploader need not send it again
        assert [j.episode_id for j in s.ingest.db.jobs("queued")] == [ep.episode_id]


# ---- a full disk, expiry ------------------------------------------------------------------------

def _mount_tmpfs(path: Path, size: str) -> str:
    """'' when a tmpfs of `size` is mounted at `path`, else why not."""
    path.mkdir(parents=True)
    if os.geteuid() != 0 or not shutil.which("mount"):
        return "mounting a tmpfs needs root"
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True)
    return "" if r.returncode == 0 else f"cannot mount a tmpfs: {r.stderr.strip()}"


def test_a_full_disk_is_507_and_nothing_half_stored_is_accepted(tmp_path):
    """A real full file system: a 6 MiB tmpfs."""
    disk = tmp_path / "disk"
    why = _mount_tmpfs(disk, "6m")
    if why:
        pytest.skip(why + "; test_a_file_size_limit_is_507 covers the write path with RLIMIT_FSIZE")
    try:
        ep = make_episode(tmp_path / "rec", "rig1-20260101T000000Z-021", size=1_500_000)
        data = ep.mcap.read_bytes()
        with LiveServer(config_for(disk / "store")) as s:
            assert create(s.port, ep, "mcap", length=7 * 2**20)[0] == 507  # refused up front: cannot fit
            send(s.port, ep, "manifest")
            url = create(s.port, ep, "mcap")[1]["location"]
            assert patch(s.port, url, 0, data[:200_000])[0] == 204
            filler = disk / "filler"  # something else fills the disk while the upload waits
            with open(filler, "wb") as f:
                with pytest.raises(OSError):
                    while True:
                        f.write(b"\0" * 65536)
                        f.flush()
            status, h, body = patch(s.port, url, 200_000, data[200_000:])
            assert status == 507 and h["upload-offset"] == "200000" and b"retry later" in body
            assert call(s.port, "HEAD", url)[1]["upload-offset"] == "200000"
            assert raw_files(disk / "store") == [] and state(s.port, ep.episode_id)["state"] == "pending"
            filler.unlink()  # space again: the client's retry goes through
            assert resume(s.port, url, data)["dexwild-episode-state"] == "stored"
            assert raw_files(disk / "store")[0].read_bytes() == data
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_a_file_size_limit_is_507_with_the_offset_at_the_last_durable_byte(tmp_path):
    """RLIMIT_FSIZE in the server's process: its writes fail with EFBIG, as on a full disk."""
    limit = 1_000_000

    def small_files() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    ep = make_episode(tmp_path / "rec", "rig1-20260101T000000Z-022", size=1_500_000)
    data = ep.mcap.read_bytes()
    server = ProcServer(tmp_path, tmp_path / "store", preexec=small_files).start()
    try:
        send(server.port, ep, "manifest")
        url = create(server.port, ep, "mcap")[1]["location"]
        assert patch(server.port, url, 0, data[:300_000])[0] == 204
        status, h, body = patch(server.port, url, 300_000, data[300_000:])
        assert status == 507 and h["upload-offset"] == "300000", body
        assert call(server.port, "HEAD", url)[1]["upload-offset"] == "300000"
        assert (tmp_path / "store" / "uploads" / (url.rsplit("/", 1)[1] + ".bin")).stat().st_size == 300_000
        assert raw_files(tmp_path / "store") == [] and state(server.port, ep.episode_id)["state"] == "pending"
    finally:
        server.stop()


def test_incomplete_uploads_expire_and_are_removed(tmp_path, ep):
    store = tmp_path / "store"
    week_ago = time.time() - 8 * 86400
    with LiveServer(config_for(store)) as s:
        stale = create(s.port, ep, "mcap")[1]["location"]
        old = create(s.port, ep, "manifest")[1]["location"]
        fresh = create(s.port, make_episode(tmp_path / "r2", "rig1-20260101T000000Z-002"), "mcap")[1]["location"]
        for url in (stale, old):
            os.utime(store / "uploads" / (url.rsplit("/", 1)[1] + ".bin"), (week_ago, week_ago))
        assert call(s.port, "HEAD", stale)[0] == 410  # known, expired: removed on the spot
        assert not (store / "uploads" / (stale.rsplit("/", 1)[1] + ".json")).exists()
    with LiveServer(config_for(store)) as s:  # the sweep at start removes the other stale one
        assert call(s.port, "HEAD", old)[0] == 404
        assert call(s.port, "HEAD", fresh)[0] == 200
    assert sorted(p.name for p in (store / "uploads").iterdir()) == sorted(
        fresh.rsplit("/", 1)[1] + sfx for sfx in (".bin", ".json"))
