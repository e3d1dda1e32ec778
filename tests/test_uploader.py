"""The uploader: its durable queue over a real data root, and the client against a real tus server on
loopback (uvicorn), through a real TCP proxy that drops, stalls or damages the connection.

Episodes are real MCAP files written by contract's writer and finished as the recorder finishes them.
"""
from __future__ import annotations

import base64
import json
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from contract import topics
from contract.manifest import read_manifest, sha256_file
from contract.metadata import EpisodeMeta
from contract.samples import JpegImage
from contract.writer import EpisodeFileWriter
from recorder.episode import finish_episode
from recorder.store import EpisodeStore
from tests.conftest import REPO
from trainer.store import RawStore
from uploader import local
from uploader.client import Uploader, UploaderBusy
from uploader.config import TokenError, UploadConfig, read_token
from uploader.queue import QueueError, UploadQueue
from yamlconfig import ConfigError, ConfigValueError, load_yaml_dataclass

uvicorn = pytest.importorskip("uvicorn")  # the server extra
from trainer.ingest.config import ServerConfig, TokenEntry
from trainer.ingest.server import build_app
from trainer.ingest.tokens import token_hash

TOKEN = "dw_" + "a1" * 20
MiB = 2**20
SESSION = "session-1"


# ---- episodes on disk ----------------------------------------------------------------------------

def make_episode(root: Path, seq: int, size: int, session: str = SESSION) -> str:
    """A finished episode of about `size` bytes (random JPEG-sized frames), as the recorder leaves it."""
    eid = f"rig-20260101T000000Z-{seq:03d}"
    (root / session).mkdir(parents=True, exist_ok=True)
    meta = EpisodeMeta(episode_id=eid, embodiment="human", sides=("right",), task="pour", collector="alice",
                       location="Main Cafeteria", session=session, start_unix_ns=1_700_000_000_000_000_000 + seq)
    partial = root / session / f"{eid}.mcap.partial"
    w = EpisodeFileWriter(partial, meta)
    rng = __import__("random").Random(seq)
    t0, n = meta.start_unix_ns, max(1, size // 60_000)
    for k in range(n):
        t = t0 + k * 16_666_667
        w.write(topics.palm_image("right", "thumb"), JpegImage(rng.randbytes(60_000), "right_thumb"), t, t)
    finish_episode(w, partial, t0, t0 + n * 16_666_667, "complete")
    return eid


def config(tmp_path: Path, url: str, token: str = TOKEN, **kw) -> UploadConfig:
    token_file = tmp_path / "token"
    token_file.write_text(token + "\n")
    token_file.chmod(0o600)
    fast = dict(chunk_mib=1, connect_timeout_s=2, read_timeout_s=1.0, backoff_base_s=0.05, backoff_max_s=0.3,
                scan_interval_s=0.2, poll_interval_s=0.05, min_free_gib=0, pause_while_recording=False)
    c = UploadConfig(server_url=url, token_file=token_file, **(fast | kw))
    c.validate()
    return c


# ---- the ingest server (trainer/ingest) on a loopback port ------------------------------------------

class LiveServer:
    """The real ingest app under uvicorn, in a thread, on a socket bound before it starts."""

    def __init__(self, store: Path, tls: tuple[Path, Path] | None = None, port: int = 0) -> None:
        self.store = store
        self.config = ServerConfig(store=store, tokens=[TokenEntry("rig-1", token_hash(TOKEN))], min_free_bytes=0)
        self.app = build_app(self.config)
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a restart takes the same port
        self.sock.bind(("127.0.0.1", port))
        self.port = self.sock.getsockname()[1]
        self.url = f"{'https' if tls else 'http'}://127.0.0.1:{self.port}"
        certs = {"ssl_certfile": str(tls[0]), "ssl_keyfile": str(tls[1])} if tls else {}
        self.uv = uvicorn.Server(uvicorn.Config(self.app, log_level="warning", lifespan="on", **certs))
        self.thread = threading.Thread(target=self.uv.run, kwargs={"sockets": [self.sock]}, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.uv.started and self.thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert self.uv.started, "the ingest server did not start"

    def stop(self) -> None:
        self.uv.should_exit = True
        self.thread.join(20)


@pytest.fixture
def server(tmp_path):
    live = LiveServer(tmp_path / "server-store")
    yield live
    live.stop()


# ---- a TCP proxy that misbehaves once, on cue -------------------------------------------------------

class Proxy:
    """Forwards loopback TCP to `port`. Armed with a mode, once the client has sent `at` more bytes it
    drops the connection ("drop"), stops forwarding while keeping it open ("stall"), or flips one
    byte ("flip"). Counts the bytes from client to server and the 460 answers back."""

    def __init__(self, port: int) -> None:
        self.target = port
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.mode, self.at, self.fired = "", 0, threading.Event()
        self.sent = 0
        self.seen = bytearray()  # everything the client sent, to read the requests back
        self.checksum_refusals = 0
        self.hide_checksum = False  # make the server look like tusd: no checksum extension
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def arm(self, mode: str, after: int) -> None:
        with self._lock:
            self.mode, self.at = mode, self.sent + after

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target))
            except OSError:  # the server is down: so is the connection through us
                client.close()
                continue
            threading.Thread(target=self._pump, args=(client, upstream), daemon=True).start()
            threading.Thread(target=self._back, args=(upstream, client), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        stalled = False
        try:
            while data := src.recv(65536):
                with self._lock:
                    self.seen += data
                    start, self.sent = self.sent, self.sent + len(data)
                    hit = self.mode and start <= self.at < self.sent
                    mode = self.mode if hit else ""
                    if hit:
                        self.mode = ""
                if mode == "drop":
                    self.fired.set()
                    dst.sendall(data[:self.at - start])
                    break
                if mode == "flip":
                    data = bytearray(data)
                    data[self.at - start] ^= 0xFF
                    self.fired.set()
                if mode == "stall":
                    stalled = True
                    self.fired.set()
                if not stalled:  # a stalled connection swallows everything until the client gives up
                    dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

    def _back(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                self.checksum_refusals += data.count(b"HTTP/1.1 460")
                if self.hide_checksum:
                    data = data.replace(b"expiration,checksum", b"expiration,xxxxxxxx")
                dst.sendall(data)
        except OSError:
            pass

    def close(self) -> None:
        self.listener.close()

    def created(self) -> list[tuple[str, str]]:
        """(episode_id, role) of every POST /files/ the client sent, in order."""
        out = []
        for head in re.findall(rb"POST /files/ HTTP/1.1\r\n(.*?)\r\n\r\n", bytes(self.seen), re.DOTALL):
            meta = re.search(rb"(?im)^upload-metadata: *(.*)$", head).group(1).strip()
            pairs = dict(p.split(b" ") for p in meta.split(b","))
            out.append((base64.b64decode(pairs[b"episode_id"]).decode(), base64.b64decode(pairs[b"role"]).decode()))
        return out


def stored_files(store: Path) -> dict[str, str]:
    """episode id -> sha256 of the MCAP in the raw store, computed from the bytes."""
    return {e.episode_id: sha256_file(e.path) for e in RawStore(store).episodes()}


def wait_for(predicate, timeout: float):
    """The predicate's first true value, polled; its last value when `timeout` passes."""
    deadline = time.monotonic() + timeout
    while not (value := predicate()) and time.monotonic() < deadline:
        time.sleep(0.02)
    return value


def run(uploader: Uploader, timeout: float = 30.0) -> None:
    uploader.start()
    try:
        assert uploader.wait_idle(timeout), uploader.state()
    finally:
        uploader.stop()


# ---- config ----------------------------------------------------------------------------------------

def test_config_refuses_bad_values_in_one_line(tmp_path):
    good = config(tmp_path, "http://127.0.0.1:1")
    for change, field in [(dict(chunk_mib=0), "chunk_mib"), (dict(server_url="ftp://x"), "server_url"),
                          (dict(server_url="http://ingest.lab.example"), "server_url"),
                          (dict(backoff_max_s=0.01, backoff_base_s=1), "backoff_max_s"),
                          (dict(bandwidth_limit_mbps=0.0), "bandwidth_limit_mbps")]:
        with pytest.raises(ConfigValueError) as info:
            replace(good, **change).validate()
        assert info.value.field == field and "\n" not in str(info.value)
    replace(good, server_url="http://ingest.lab.example", allow_insecure_http=True).validate()
    yaml = tmp_path / "up.yaml"
    yaml.write_text("server_url: https://ingest.lab.example\ntoken_file: token\nchunk_mib: 5000\n")
    with pytest.raises(ConfigError, match=r"up.yaml:3: chunk_mib: must be between 1 and 1024"):
        load_yaml_dataclass(UploadConfig, yaml)


def test_token_file_must_exist_hold_one_token_and_be_private(tmp_path):
    path = tmp_path / "token"
    with pytest.raises(TokenError, match="does not exist"):
        read_token(path)
    path.write_text("dw_secret\n")
    path.chmod(0o644)
    with pytest.raises(TokenError, match="chmod 600"):
        read_token(path)
    path.chmod(0o600)
    assert read_token(path) == "dw_secret"
    path.write_text("two tokens\n")
    with pytest.raises(TokenError, match="one token"):
        read_token(path)


# ---- the queue -------------------------------------------------------------------------------------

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


# ---- the client against the ingest server ----------------------------------------------------------

@pytest.fixture
def proxy(server):
    p = Proxy(server.port)
    yield p
    p.close()


def sha_of(root: Path, eid: str) -> str:
    return read_manifest(root / SESSION / f"{eid}.json").sha256


def test_several_episodes_uploaded_verified_byte_identical(tmp_path, server, proxy):
    root = tmp_path / "data"
    ids = [make_episode(root, i, 1_500_000 + 300_000 * i) for i in range(3)]
    up = Uploader(root, config(tmp_path, proxy.url))
    run(up)
    s = up.state()
    assert (s.done, s.failed, s.queued, s.uploading) == (3, 0, 0, 0)
    assert s.bytes_done == s.bytes_total > 4_500_000
    assert stored_files(server.store) == {eid: sha_of(root, eid) for eid in ids}
    assert proxy.created() == [(eid, r) for eid in ids for r in ("manifest", "mcap")]  # in order, manifest first
    assert all((root / SESSION / f"{eid}.mcap").exists() for eid in ids)  # disk not short: kept
    sent = proxy.sent
    run(Uploader(root, config(tmp_path, proxy.url)))  # again: nothing is sent twice
    assert proxy.sent == sent
    for f in root.glob("upload-queue.sqlite*"):  # the queue lost: rebuilt, the server says "stored"
        f.unlink()
    up = Uploader(root, config(tmp_path, proxy.url))
    run(up)
    assert up.state().done == 3 and stored_files(server.store) == {eid: sha_of(root, eid) for eid in ids}
    manifests = sum((root / SESSION / f"{eid}.json").stat().st_size for eid in ids)
    assert proxy.sent - sent < manifests + 32 * 1024  # manifests and headers; no MCAP byte again


def test_trashed_episode_never_sent_and_deletion_sent_after_upload(tmp_path, server, proxy):
    root = tmp_path / "data"
    keep, gone = make_episode(root, 1, 300_000), make_episode(root, 2, 300_000)
    EpisodeStore(root).trash(gone)
    run(Uploader(root, config(tmp_path, proxy.url)))
    assert [eid for eid, _ in proxy.created()] == [keep, keep]
    assert gone.encode() not in proxy.seen and base64.b64encode(gone.encode()) not in proxy.seen
    EpisodeStore(root).trash(keep)
    run(Uploader(root, config(tmp_path, proxy.url)))
    assert f"DELETE /episodes/{keep} ".encode() in proxy.seen
    assert UploadQueue(root).get(keep).state == "deleted_sent"
    assert keep not in stored_files(server.store)
    assert list((server.store / "deleted").rglob(f"{keep}.mcap"))  # moved aside by the server, not destroyed


def test_local_copies_removed_only_when_verified_old_enough_and_disk_short(tmp_path, server):
    root = tmp_path / "data"
    eid = make_episode(root, 1, 200_000)
    mcap = root / SESSION / f"{eid}.mcap"
    run(Uploader(root, config(tmp_path, server.url, retention_days=0, min_free_gib=0)))  # disk not short
    assert mcap.exists()
    run(Uploader(root, config(tmp_path, server.url, retention_days=1, min_free_gib=90_000)))  # too recent
    assert mcap.exists()
    run(Uploader(root, config(tmp_path, server.url, retention_days=0, min_free_gib=90_000)))
    assert not mcap.exists() and not mcap.with_suffix(".json").exists()
    assert UploadQueue(root).get(eid).state == "removed_local"
    assert eid in stored_files(server.store)


def test_wrong_token_fails_in_plain_words_until_the_token_file_changes(tmp_path, server):
    root = tmp_path / "data"
    eid = make_episode(root, 1, 200_000)
    cfg = config(tmp_path, server.url, token="dw_wrong")
    up = Uploader(root, cfg)
    up.start()
    try:
        s = wait_for(lambda: up.state().failed == 1 and up.state(), 10)
        assert s.failed == 1 and s.blocked == "server refused the token"
        assert s.episodes[0].last_error == "server refused the token"
        assert not stored_files(server.store) and not list((server.store / "uploads").iterdir())
        cfg.token_file.write_text(TOKEN + "\n")
        os.utime(cfg.token_file, (time.time() + 5, time.time() + 5))  # a new stamp even within one tick
        assert wait_for(lambda: up.state().done == 1, 15), up.state()
        assert eid in stored_files(server.store) and not up.state().blocked
    finally:
        up.stop()


def test_server_disk_full_is_told_and_retried_later(tmp_path, server):
    root = tmp_path / "data"
    eid = make_episode(root, 1, 200_000)
    server.config.min_free_bytes = 2**62  # the server now answers 507
    up = Uploader(root, config(tmp_path, server.url))
    up.start()
    try:
        s = wait_for(lambda: up.state().last_error == "server disk full" and up.state(), 10)
        assert s and s.failed == 0 and s.done == 0 and not stored_files(server.store)
        server.config.min_free_bytes = 0
        assert wait_for(lambda: up.state().done == 1, 15), up.state()
    finally:
        up.stop()
    assert stored_files(server.store) == {eid: sha_of(root, eid)}


def test_paused_while_recording_and_by_hand(tmp_path, server):
    root = tmp_path / "data"
    eid = make_episode(root, 1, 200_000)
    partial = root / SESSION / "rig-20260101T000000Z-002.mcap.partial"
    partial.write_bytes(b"being written")
    up = Uploader(root, config(tmp_path, server.url, pause_while_recording=True))
    up.start()
    try:
        assert wait_for(lambda: (s := up.state()).paused == "recording" and s.queued == 1, 5)  # scanned, held
        assert not stored_files(server.store)
        os.utime(partial, (time.time() - 60, time.time() - 60))  # a crash's leftover: holds nothing back
        up.pause()
        assert up.state().paused == "paused"
        up.resume()
        assert wait_for(lambda: up.state().done == 1, 15), up.state()
    finally:
        up.stop()
    assert eid in stored_files(server.store)


def test_worker_thread_runs_at_lower_priority_than_the_process(tmp_path):
    seen = {}

    def probe():
        local.lower_priority()
        seen["thread"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    assert seen["thread"] > os.getpriority(os.PRIO_PROCESS, 0)  # only that thread, not the recorder's


def test_second_uploader_on_the_same_data_root_is_refused(tmp_path, server):
    root = tmp_path / "data"
    root.mkdir()
    first = Uploader(root, config(tmp_path, server.url))
    first.start()
    try:
        with pytest.raises(UploaderBusy, match="uploader"):
            Uploader(root, config(tmp_path, server.url)).start()
    finally:
        first.stop()


@pytest.mark.parametrize("mode", ["drop", "stall"])
def test_connection_dropped_or_stalled_mid_chunk_backs_off_and_resumes(tmp_path, server, proxy, mode, caplog):
    root = tmp_path / "data"
    eid = make_episode(root, 1, 3_000_000)
    up = Uploader(root, config(tmp_path, proxy.url))
    proxy.arm(mode, int(1.5 * MiB))  # in the MCAP's second chunk
    with caplog.at_level("INFO", logger="uploader.client"):
        run(up)
    assert proxy.fired.is_set()
    said = {"drop": "connection dropped", "stall": "server stopped answering (nothing for 1 s)"}[mode]
    assert any(r.getMessage().startswith(said) and "next try in" in r.getMessage() for r in caplog.records), \
        [r.getMessage() for r in caplog.records]
    e = up.state().episodes[0]
    assert e.state == "verified" and e.attempts >= 1
    assert stored_files(server.store) == {eid: sha_of(root, eid)}
    size = (root / SESSION / f"{eid}.mcap").stat().st_size
    assert proxy.sent < size + 2 * MiB  # resumed, not sent again from the start


def test_byte_flipped_in_transit_is_resent_never_stored_corrupt(tmp_path, server, proxy):
    root = tmp_path / "data"
    eid = make_episode(root, 1, 2_500_000)
    proxy.arm("flip", int(1.3 * MiB))
    run(Uploader(root, config(tmp_path, proxy.url)))
    assert proxy.fired.is_set() and proxy.checksum_refusals == 1  # the chunk came back 460, was sent again
    assert stored_files(server.store) == {eid: sha_of(root, eid)}


def test_byte_flipped_without_checksums_is_rejected_then_sent_again_whole(tmp_path, server, proxy):
    """As against tusd (no checksum extension): only the final sha256 finds it; the episode goes again."""
    root = tmp_path / "data"
    eid = make_episode(root, 1, 2_500_000)
    proxy.hide_checksum = True
    proxy.arm("flip", int(1.3 * MiB))
    up = Uploader(root, config(tmp_path, proxy.url))
    run(up)
    assert proxy.fired.is_set() and b"Upload-Checksum" not in proxy.seen, (up.state(), proxy.sent)
    assert stored_files(server.store) == {eid: sha_of(root, eid)}
    row = UploadQueue(root).get(eid)
    assert row.state == "verified" and row.rejections == 1
    assert [role for _, role in proxy.created()] == ["manifest", "mcap", "manifest", "mcap"]


def test_client_killed_mid_upload_resumes_without_resending_confirmed_bytes(tmp_path, server, proxy):
    root = tmp_path / "data"
    eid = make_episode(root, 1, 6_000_000)
    config(tmp_path, proxy.url)  # the token file
    rig = tmp_path / "rig.yaml"
    base = (REPO / "configs" / "sim-single.yaml").read_text().replace("data_root: ../data/sim-single", f"data_root: {root}")
    upload = (f"upload:\n  server_url: {proxy.url}\n  token_file: token\n  chunk_mib: 1\n  read_timeout_s: 2\n"
              "  backoff_base_s: 0.05\n  backoff_max_s: 0.3\n  poll_interval_s: 0.05\n  min_free_gib: 0\n"
              "  pause_while_recording: false\n")
    rig.write_text(base + upload + "  bandwidth_limit_mbps: 16\n")
    cmd = [sys.executable, "-m", "app.upload", "--config", str(rig), "--once", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for(lambda: proxy.sent >= 2.5 * MiB or proc.poll() is not None, 30)
    assert proc.poll() is None, proc.stdout.read()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert eid not in stored_files(server.store)
    rig.write_text(base + upload)  # no bandwidth limit now
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    assert stored_files(server.store) == {eid: sha_of(root, eid)}
    size = (root / SESSION / f"{eid}.mcap").stat().st_size + (root / SESSION / f"{eid}.json").stat().st_size
    assert size < proxy.sent < size + MiB + 64 * 1024  # all of it, once, plus at most the killed chunk (+ headers)
    assert len(proxy.created()) == 2  # resumed the same uploads, none made anew


def test_server_restarted_mid_upload_client_resumes(tmp_path):
    root = tmp_path / "data"
    eid = make_episode(root, 1, 4_000_000)
    first = LiveServer(tmp_path / "server-store")
    proxy = Proxy(first.port)
    up = Uploader(root, config(tmp_path, proxy.url, bandwidth_limit_mbps=16))
    up.start()
    try:
        wait_for(lambda: proxy.sent >= 1.5 * MiB, 20)
        first.stop()  # mid-upload
        assert wait_for(lambda: up.state().last_error.startswith(("connection dropped", "server not reachable")), 10)
        second = LiveServer(tmp_path / "server-store", port=first.port)  # same store, same port
        try:
            assert wait_for(lambda: up.state().done == 1, 30), up.state()
            assert stored_files(second.store) == {eid: sha_of(root, eid)}
        finally:
            second.stop()
    finally:
        up.stop()
        proxy.close()
    size = (root / SESSION / f"{eid}.mcap").stat().st_size
    assert proxy.sent < size + 2 * MiB  # resumed from the offset the restarted server read back
    assert len(proxy.created()) == 2


def test_upload_command_without_upload_section_is_one_line(tmp_path):
    rig = tmp_path / "rig.yaml"
    rig.write_text((REPO / "configs" / "sim-single.yaml").read_text())
    r = subprocess.run([sys.executable, "-m", "app.upload", "--config", str(rig), "--once"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "has no upload: section" in r.stderr, r.stderr


@pytest.mark.skipif(not shutil.which("openssl"), reason="openssl (to make a test certificate) is not installed")
def test_https_with_the_labs_own_ca_and_refused_without_it(tmp_path):
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1"],
                   check=True, capture_output=True, timeout=60)
    live = LiveServer(tmp_path / "server-store", tls=(cert, key))
    try:
        root = tmp_path / "data"
        eid = make_episode(root, 1, 200_000)
        up = Uploader(root, config(tmp_path, live.url))  # the system's CAs only: not trusted
        up.start()
        try:
            s = wait_for(lambda: "TLS certificate of 127.0.0.1 not trusted" in up.state().last_error and up.state(), 10)
            assert s and s.done == 0 and s.failed == 0  # may be a Wi-Fi login page: retried, not given up
        finally:
            up.stop()
        run(Uploader(root, config(tmp_path, live.url, ca_file=cert)))
        assert stored_files(live.store) == {eid: sha_of(root, eid)}
    finally:
        live.stop()
