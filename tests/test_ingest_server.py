"""The ingest server (trainer/ingest, docs/UPLOAD.md) on a real uvicorn on loopback: real episode
files, real sockets, two independent tus clients (tuspy, tus-js-client), real processes killed."""
from __future__ import annotations

import base64
import hashlib
import http.client
import json
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import uvicorn

from contract.manifest import make_manifest, manifest_path, read_manifest, write_manifest
from contract.metadata import EpisodeMeta
from contract.samples import JpegImage
from contract.writer import EpisodeFileWriter
from recorder.episode import meta_dict
from tests.conftest import REPO
from trainer.ingest.config import ServerConfig, TokenEntry, load_server_config
from trainer.ingest.jobs import IngestDB
from trainer.ingest.server import build_app
from trainer.ingest.tokens import new_token_text, token_hash
from trainer.store import RawStore
from yamlconfig import ConfigError

TOKEN = "dw_test-token-for-the-ingest-tests"
T0 = 1_780_000_000_000_000_000


# ---- episodes, servers, a minimal tus client ----------------------------------------------------

@dataclass
class Episode:
    episode_id: str
    mcap: Path
    json: Path

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.mcap.read_bytes()).hexdigest()


def make_episode(folder: Path, episode_id: str, size: int = 200_000, seed: int = 0) -> Episode:
    """A real episode file (contract writer, JPEG-typed frames of random bytes) and its manifest."""
    folder.mkdir(parents=True, exist_ok=True)
    meta = EpisodeMeta(episode_id, "human", ("right",), "pour", collector="ana", location="Main Cafeteria")
    path = folder / f"{episode_id}.mcap"
    w = EpisodeFileWriter(path, meta)
    rng = np.random.default_rng(seed)
    for i in range(max(1, size // 16_384)):
        w.write("/right/palm/thumb/image", JpegImage(rng.bytes(16_384), "right_palm_thumb"), T0 + i * 16_000_000, T0 + i * 16_000_000)
    sha, n = w.finish(1.0)
    topics = {t: s.summary(1.0) for t, s in w.stats.items()}
    write_manifest(manifest_path(path), make_manifest(path, meta_dict(meta), topics, sha, n, "complete", T0, T0 + 10**9))
    return Episode(episode_id, path, manifest_path(path))


def metadata(ep: Episode, role: str, override: dict | None = None) -> str:
    f = ep.json if role == "manifest" else ep.mcap
    fields = {"episode_id": ep.episode_id, "role": role, "sha256": hashlib.sha256(f.read_bytes()).hexdigest(),
              "filename": f.name, "collector": "ana", "location": "Main Cafeteria", "task": "pour"} | (override or {})
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in fields.items())


def config_for(store: Path, **kw) -> ServerConfig:
    return ServerConfig(store=store, tokens=[TokenEntry("rig-1", token_hash(TOKEN))], min_free_bytes=0, **kw)


class LiveServer:
    """uvicorn serving the ingest app in a thread, on a socket bound before it starts."""

    def __init__(self, config: ServerConfig) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.app = build_app(config)
        self.uv = uvicorn.Server(uvicorn.Config(self.app, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.uv.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.uv.started and self.thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert self.uv.started, "the server did not start"
        return self

    def __exit__(self, *exc) -> None:
        self.uv.should_exit = True
        self.thread.join(20)

    @property
    def ingest(self):
        return self.app.state.ingest


def call(port: int, method: str, path: str, body: bytes | None = None, headers: dict | None = None,
         token: str | None = TOKEN) -> tuple[int, dict[str, str], bytes]:
    h = {"Tus-Resumable": "1.0.0"} | ({"Authorization": f"Bearer {token}"} if token else {}) | (headers or {})
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    try:
        conn.request(method, path, body=body, headers=h)
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


def create(port: int, ep: Episode, role: str, length: int | None = None, meta: dict | None = None) -> tuple[int, dict, bytes]:
    f = ep.json if role == "manifest" else ep.mcap
    n = f.stat().st_size if length is None else length
    return call(port, "POST", "/files/", headers={"Upload-Length": str(n), "Upload-Metadata": metadata(ep, role, meta)})


def patch(port: int, url: str, offset: int, data: bytes, checksum: bytes | None = None) -> tuple[int, dict, bytes]:
    h = {"Content-Type": "application/offset+octet-stream", "Upload-Offset": str(offset)}
    if checksum is not None:
        h["Upload-Checksum"] = "sha256 " + base64.b64encode(checksum).decode()
    return call(port, "PATCH", url, data, h)


def send(port: int, ep: Episode, role: str, data: bytes | None = None, chunk: int = 64 * 1024) -> dict:
    """One file through our minimal client: create, then PATCH in chunks with sha256 checksums."""
    f = ep.json if role == "manifest" else ep.mcap
    data = f.read_bytes() if data is None else data
    status, h, body = create(port, ep, role)
    if status == 200:
        return h
    assert status == 201, body
    url, offset = h["location"], 0
    while True:
        piece = data[offset:offset + chunk]
        status, h, body = patch(port, url, offset, piece, hashlib.sha256(piece).digest())
        assert status == 204, body
        offset = int(h["upload-offset"])
        if offset >= len(data):
            return h


def upload_episode(port: int, ep: Episode, chunk: int = 64 * 1024) -> dict:
    send(port, ep, "manifest", chunk=chunk)
    return send(port, ep, "mcap", chunk=chunk)


def state(port: int, episode_id: str) -> dict:
    status, _, body = call(port, "GET", f"/episodes/{episode_id}")
    return json.loads(body) if status == 200 else {"status": status, "text": body.decode()}


def raw_files(store: Path) -> list[Path]:
    return sorted((store / "raw").rglob("*.mcap")) if (store / "raw").exists() else []


def assert_nothing_stored(store: Path) -> None:
    assert raw_files(store) == []
    assert not any((store / "uploads").glob("*.bin")) if (store / "uploads").exists() else True
    if (store / "ingest.sqlite").exists():
        db = IngestDB(store)
        assert db.episodes("stored") == [] and db.jobs() == []
        db.close()


@pytest.fixture
def server(tmp_path):
    with LiveServer(config_for(tmp_path / "store")) as s:
        yield s


@pytest.fixture
def ep(tmp_path) -> Episode:
    return make_episode(tmp_path / "rec" / "s1", "rig1-20260101T000000Z-001")


# ---- the protocol, with our minimal client ------------------------------------------------------

def test_options_needs_no_token_and_advertises_the_extensions(server):
    status, h, _ = call(server.port, "OPTIONS", "/files/", token=None, headers={"Tus-Resumable": ""})
    assert status == 204
    assert h["tus-resumable"] == "1.0.0" and h["tus-version"] == "1.0.0"
    assert set(h["tus-extension"].split(",")) == {"creation", "termination", "expiration", "checksum"}
    assert "sha256" in h["tus-checksum-algorithm"].split(",") and int(h["tus-max-size"]) > 0


def test_an_episode_uploaded_is_stored_byte_identical_and_a_job_is_queued(server, ep, tmp_path):
    last = upload_episode(server.port, ep, chunk=50_000)
    assert last["dexwild-episode-state"] == "stored"
    store = tmp_path / "store"
    stored, = raw_files(store)
    assert stored == store / "raw" / "ana" / "Main_Cafeteria" / "pour" / ep.mcap.name  # as store import puts it
    assert stored.read_bytes() == ep.mcap.read_bytes()
    assert read_manifest(manifest_path(stored)) == read_manifest(ep.json)
    assert state(server.port, ep.episode_id) == {"episode_id": ep.episode_id, "state": "stored", "sha256": ep.sha256,
                                                 "bytes": ep.mcap.stat().st_size, "reason": ""}
    status, _, body = call(server.port, "GET", "/episodes")
    assert status == 200 and [e["episode_id"] for e in json.loads(body)] == [ep.episode_id]
    job, = server.ingest.db.jobs()
    assert (job.episode_id, job.kind, job.state) == (ep.episode_id, "process", "queued")
    assert list((store / "uploads").iterdir()) == []  # nothing left behind
    # The job table is what processing takes: claim moves the job to running, once.
    assert server.ingest.db.claim().job_id == job.job_id and server.ingest.db.claim() is None


def test_head_reports_the_durable_offset_and_the_upload_expires(server, ep):
    status, h, _ = create(server.port, ep, "mcap")
    url = h["location"]
    assert status == 201 and url.startswith("/files/") and "GMT" in h["upload-expires"]
    data = ep.mcap.read_bytes()
    assert patch(server.port, url, 0, data[:1000])[0] == 204
    status, h, _ = call(server.port, "HEAD", url)
    assert status == 200 and h["upload-offset"] == "1000" and h["upload-length"] == str(len(data))
    assert h["cache-control"] == "no-store" and "GMT" in h["upload-expires"]
    assert patch(server.port, url, 0, data[:10])[0] == 409  # not the server's offset
    assert state(server.port, ep.episode_id)["state"] == "pending"
    assert call(server.port, "HEAD", "/files/" + "0" * 32)[0] == 404
    assert call(server.port, "HEAD", "/files/..%2f..%2fetc")[0] == 404
    assert call(server.port, "DELETE", url)[0] == 204  # termination
    assert call(server.port, "HEAD", url)[0] == 404 and state(server.port, ep.episode_id)["status"] == 404


def test_a_chunk_whose_checksum_does_not_match_is_460_and_discarded(server, ep):
    data = ep.mcap.read_bytes()
    url = create(server.port, ep, "mcap")[1]["location"]
    status, h, body = patch(server.port, url, 0, data[:5000], hashlib.sha256(b"something else").digest())
    assert status == 460, body
    assert call(server.port, "HEAD", url)[1]["upload-offset"] == "0"
    status, h, body = call(server.port, "PATCH", url, data[:10], {"Content-Type": "application/offset+octet-stream",
                                                                  "Upload-Offset": "0", "Upload-Checksum": "crc99 AAAA"})
    assert status == 400 and b"not supported" in body
    assert patch(server.port, url, 0, data[:5000], hashlib.sha256(data[:5000]).digest())[1]["upload-offset"] == "5000"


def test_a_body_that_would_pass_the_length_is_400_with_nothing_written(server, ep):
    data = ep.mcap.read_bytes()
    url = create(server.port, ep, "mcap")[1]["location"]
    assert patch(server.port, url, 0, data[:100])[0] == 204
    status, _, body = patch(server.port, url, 100, data[100:] + b"one too many")
    assert status == 400 and b"Upload-Length" in body
    # Without Content-Length (chunked), the excess is found while streaming: the chunk is cut back whole.
    pieces = iter([data[100:len(data) // 2], data[len(data) // 2:], b"extra"])
    try:
        status, _, body = call(server.port, "PATCH", url, pieces, {"Content-Type": "application/offset+octet-stream",
                                                                 "Upload-Offset": "100", "Transfer-Encoding": "chunked"})
        assert status == 400, body
    except (ConnectionResetError, BrokenPipeError):
        pass  # the server answered and closed while the client still sent: it may see a reset instead
    wait_until(lambda: settled(server.ingest.uploads.get(url.rsplit("/", 1)[1])), "the refused PATCH to end")
    assert call(server.port, "HEAD", url)[1]["upload-offset"] == "100"
    assert (server.ingest.uploads.folder / (url.rsplit("/", 1)[1] + ".bin")).stat().st_size == 100


@pytest.mark.parametrize("token", [None, "dw_wrong", ""])
def test_a_missing_or_wrong_token_is_401_and_nothing_is_stored(tmp_path, ep, token):
    store = tmp_path / "store"
    with LiveServer(config_for(store)) as s:
        url = create(s.port, ep, "mcap")[1]["location"]  # made with the right token
        for method, path, body, headers in [
            ("POST", "/files/", None, {"Upload-Length": "10", "Upload-Metadata": metadata(ep, "mcap")}),
            ("HEAD", url, None, {}),
            ("PATCH", url, b"0123456789", {"Content-Type": "application/offset+octet-stream", "Upload-Offset": "0"}),
            ("DELETE", url, None, {}),
            ("GET", "/episodes", None, {}),
            ("GET", f"/episodes/{ep.episode_id}", None, {}),
            ("DELETE", f"/episodes/{ep.episode_id}", None, {}),
        ]:
            status, h, _ = call(s.port, method, path, body, headers, token=token)
            assert status == 401, (method, path)
        assert s.ingest.uploads.all()[0].durable_offset == 0 and len(s.ingest.uploads.all()) == 1
    assert raw_files(store) == []


def test_another_device_can_neither_touch_an_upload_nor_delete_an_episode(tmp_path, ep):
    other = "dw_the-other-device"
    config = config_for(tmp_path / "store")
    config.tokens.append(TokenEntry("rig-2", token_hash(other)))
    with LiveServer(config) as s:
        send(s.port, ep, "manifest")
        url = create(s.port, ep, "mcap")[1]["location"]
        assert call(s.port, "HEAD", url, token=other)[0] == 404
        status = call(s.port, "PATCH", url, ep.mcap.read_bytes(), {"Content-Type": "application/offset+octet-stream",
                                                                    "Upload-Offset": "0"}, token=other)[0]
        assert status == 404 and s.ingest.uploads.get(url.rsplit("/", 1)[1]).durable_offset == 0
        assert resume(s.port, url, ep.mcap.read_bytes())["dexwild-episode-state"] == "stored"
        assert call(s.port, "DELETE", f"/episodes/{ep.episode_id}", token=other)[0] == 409
        assert state(s.port, ep.episode_id)["state"] == "stored" and len(raw_files(tmp_path / "store")) == 1


@pytest.mark.parametrize("field,value,why", [
    ("episode_id", "../../etc/passwd", "not a safe name"),
    ("episode_id", "a/b", "not a safe name"),
    ("episode_id", "..", "not a safe name"),
    ("episode_id", "", "lacks episode_id"),
    ("filename", "../x.mcap", "not a safe name"),
    ("filename", "x.txt", "must be named"),
    ("role", "video", "role"),
    ("sha256", "abc", "64 lowercase hex"),
    ("collector", "a\nb", "control characters"),
])
def test_bad_metadata_is_400_with_a_one_line_reason(server, ep, tmp_path, field, value, why):
    status, _, body = create(server.port, ep, "mcap", meta={field: value})
    assert status == 400 and why in body.decode() and body.decode().count("\n") == 1, body
    status, _, body = call(server.port, "POST", "/files/", headers={"Upload-Length": "5", "Upload-Metadata": "episode_id !!notbase64"})
    assert status == 400 and b"base64" in body
    assert server.ingest.uploads.all() == [] and list((tmp_path / "store" / "uploads").iterdir()) == []


def test_too_large_is_413(tmp_path, ep):
    with LiveServer(config_for(tmp_path / "store", max_upload_bytes=1000)) as s:
        status, _, body = create(s.port, ep, "mcap", length=1001)
        assert status == 413 and b"limit" in body
        assert create(s.port, ep, "manifest", length=17 * 2**20)[0] == 413  # a "manifest" that big is not one
        assert s.ingest.uploads.all() == []


def test_a_flipped_byte_is_rejected_nothing_stored_and_a_resend_is_stored(server, ep, tmp_path):
    bad = bytearray(ep.mcap.read_bytes())
    bad[len(bad) // 2] ^= 0x01  # damaged in transit; the metadata still carries the true sha256
    send(server.port, ep, "manifest")
    last = send(server.port, ep, "mcap", data=bytes(bad))
    assert last["dexwild-episode-state"] == "rejected"
    st = state(server.port, ep.episode_id)
    assert st["state"] == "rejected" and "corrupted in transit" in st["reason"]
    assert_nothing_stored(tmp_path / "store")
    assert upload_episode(server.port, ep)["dexwild-episode-state"] == "stored"  # the client re-sends
    assert raw_files(tmp_path / "store")[0].read_bytes() == ep.mcap.read_bytes()


def test_a_manifest_that_does_not_match_its_mcap_is_rejected(server, ep, tmp_path):
    other = make_episode(tmp_path / "rec2", ep.episode_id, seed=5)  # same id, other bytes
    send(server.port, other, "manifest")
    last = send(server.port, ep, "mcap")
    assert last["dexwild-episode-state"] == "rejected"
    assert "differs from its manifest" in state(server.port, ep.episode_id)["reason"]
    assert_nothing_stored(tmp_path / "store")


def test_the_same_episode_twice_is_stored_once(server, ep, tmp_path):
    upload_episode(server.port, ep)
    status, h, _ = create(server.port, ep, "mcap")
    assert status == 200 and h["dexwild-episode-state"] == "stored" and "location" not in h
    assert create(server.port, ep, "manifest")[0] == 200  # the very manifest it stored
    # A generic client that sends a copy anyway (manifest text differing only in layout): accepted, discarded.
    relaid = make_episode(tmp_path / "copy", ep.episode_id)
    relaid.json.write_text(json.dumps(json.loads(ep.json.read_text())), encoding="utf-8")
    assert send(server.port, relaid, "manifest")["dexwild-episode-state"] == "stored"
    assert len(raw_files(tmp_path / "store")) == 1 and len(server.ingest.db.jobs()) == 1
    assert server.ingest.uploads.all() == []


def test_a_different_file_under_a_stored_id_is_409(server, ep, tmp_path):
    upload_episode(server.port, ep)
    other = make_episode(tmp_path / "rec2", ep.episode_id, seed=9)
    status, _, body = create(server.port, other, "mcap")
    assert status == 409 and b"already stored" in body
    # ... and at completion, when only the bytes tell (a manifest for other contents).
    url = create(server.port, other, "manifest")[1]["location"]
    data = other.json.read_bytes()
    status, h, body = patch(server.port, url, 0, data)
    assert status == 409 and h["dexwild-episode-state"] == "stored"
    stored, = raw_files(tmp_path / "store")
    assert stored.read_bytes() == ep.mcap.read_bytes()


def test_deleting_an_episode_moves_it_out_of_the_raw_store(server, ep, tmp_path):
    store = tmp_path / "store"
    upload_episode(server.port, ep)
    assert call(server.port, "DELETE", f"/episodes/{ep.episode_id}")[0] == 204
    assert raw_files(store) == [] and RawStore(store).episodes() == []
    moved = store / "deleted" / "ana" / "Main_Cafeteria" / "pour" / ep.mcap.name
    assert moved.read_bytes() == ep.mcap.read_bytes() and read_manifest(manifest_path(moved)).sha256 == ep.sha256
    assert call(server.port, "DELETE", f"/episodes/{ep.episode_id}")[0] == 204  # idempotent
    status, _, body = call(server.port, "GET", f"/episodes/{ep.episode_id}")
    assert status == 404 and b"deleted" in body
    assert [j.kind for j in server.ingest.db.jobs()] == ["process", "remove"]
    assert call(server.port, "DELETE", "/episodes/never-seen")[0] == 404
    assert call(server.port, "GET", "/episodes/..")[0] == 400


# ---- cut connections, a killed server, preemption -----------------------------------------------

def raw_patch(port: int, url: str, offset: int, length: int, data: bytes, checksum: bytes | None = None) -> socket.socket:
    """A PATCH announcing `length` body bytes of which only `data` is sent; the socket stays open."""
    s = socket.create_connection(("127.0.0.1", port), timeout=30)
    head = (f"PATCH {url} HTTP/1.1\r\nHost: 127.0.0.1\r\nTus-Resumable: 1.0.0\r\nAuthorization: Bearer {TOKEN}\r\n"
            f"Content-Type: application/offset+octet-stream\r\nUpload-Offset: {offset}\r\nContent-Length: {length}\r\n")
    if checksum is not None:
        head += f"Upload-Checksum: sha256 {base64.b64encode(checksum).decode()}\r\n"
    s.sendall((head + "\r\n").encode() + data)
    return s


def wait_until(predicate, what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"gave up waiting for {what}"
        time.sleep(0.02)


def settled(upload) -> bool:
    return upload.write_lock is not None and not upload.write_lock.locked()


def resume(port: int, url: str, data: bytes) -> dict:
    offset = int(call(port, "HEAD", url)[1]["upload-offset"])
    status, h, body = patch(port, url, offset, data[offset:], hashlib.sha256(data[offset:]).digest())
    assert status == 204, body
    return h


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
        w = ChunkWriter(table.create(info), None)
        w.write([f.read_bytes()])
        w.commit()
        w.close()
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


# ---- two independent tus clients ----------------------------------------------------------------

def labels(ep: Episode, role: str) -> dict[str, str]:
    f = ep.json if role == "manifest" else ep.mcap
    return {"episode_id": ep.episode_id, "role": role, "sha256": hashlib.sha256(f.read_bytes()).hexdigest(),
            "filename": f.name, "collector": "ana", "location": "Main Cafeteria", "task": "pour"}


def test_tuspy_uploads_an_episode_that_is_stored_intact(server, tmp_path):
    tus = pytest.importorskip("tusclient.client", reason="tuspy (PyPI) is not installed: pip install tuspy")

    ep = make_episode(tmp_path / "rec", "rig1-20260101T000000Z-011", size=600_000)
    c = tus.TusClient(f"http://127.0.0.1:{server.port}/files/", headers={"Authorization": f"Bearer {TOKEN}"})
    for role, f in (("manifest", ep.json), ("mcap", ep.mcap)):
        # upload_checksum: tuspy sends sha1 per chunk, which the server checks too.
        c.uploader(file_path=str(f), chunk_size=128 * 1024, metadata=labels(ep, role), upload_checksum=True).upload()
    assert state(server.port, ep.episode_id)["state"] == "stored"
    assert raw_files(tmp_path / "store")[0].read_bytes() == ep.mcap.read_bytes()


@pytest.fixture(scope="module")
def tus_js(tmp_path_factory) -> Path:
    """tus-js-client from the npm registry, in a temporary folder (skipped, saying why, when it cannot be had)."""
    if not shutil.which("node") or not shutil.which("npm"):
        pytest.skip("node and npm are not installed; tus-js-client runs under node")
    folder = tmp_path_factory.mktemp("tusjs")
    try:
        r = subprocess.run(["npm", "install", "--no-audit", "--no-fund", "--silent", "tus-js-client@4"], cwd=folder,
                           capture_output=True, text=True, timeout=180)
    except subprocess.TimeoutExpired:
        pytest.skip("npm install tus-js-client took over 180 s (no registry?)")
    if r.returncode != 0:
        pytest.skip(f"npm cannot install tus-js-client: {(r.stderr or r.stdout).strip().splitlines()[-1:]}")
    return folder


JS_UPLOAD = """
const tus = require('tus-js-client'); const fs = require('fs');
const [endpoint, token, jobs] = process.argv.slice(2);
function up(job) {
  return new Promise((resolve, reject) => {
    const u = new tus.Upload(fs.readFileSync(job.path), {endpoint, metadata: job.metadata, chunkSize: 100000,
      headers: {Authorization: 'Bearer ' + token}, retryDelays: [0, 100, 500],
      onError: reject, onSuccess: () => resolve(u.url)});
    u.start();
  });
}
(async () => { for (const job of JSON.parse(jobs)) console.log('uploaded', await up(job)); })()
  .catch((e) => { console.error(String(e)); process.exit(1); });
"""


def test_tus_js_client_uploads_an_episode_that_is_stored_intact(server, tmp_path, tus_js):
    ep = make_episode(tmp_path / "rec", "rig1-20260101T000000Z-012", size=500_000)
    script = tus_js / "upload.js"
    script.write_text(JS_UPLOAD, encoding="utf-8")
    jobs = [{"path": str(f), "metadata": labels(ep, role)} for role, f in (("manifest", ep.json), ("mcap", ep.mcap))]
    r = subprocess.run(["node", str(script), f"http://127.0.0.1:{server.port}/files/", TOKEN, json.dumps(jobs)],
                       cwd=tus_js, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("uploaded http://127.0.0.1") == 2
    assert state(server.port, ep.episode_id)["state"] == "stored"
    assert raw_files(tmp_path / "store")[0].read_bytes() == ep.mcap.read_bytes()


# ---- many clients, a full disk, expiry ----------------------------------------------------------

def test_three_clients_with_twenty_episodes_each_at_once_are_all_intact(server, tmp_path):
    episodes = [[make_episode(tmp_path / f"rec{c}", f"rig{c}-20260101T000000Z-{i:03d}", size=40_000, seed=c * 100 + i)
                 for i in range(20)] for c in range(3)]
    errors: list[BaseException] = []

    def client(eps: list[Episode]) -> None:
        try:
            for e in eps:
                upload_episode(server.port, e, chunk=16_384)
        except BaseException as e:  # noqa: BLE001 (reported below, in the test's thread)
            errors.append(e)

    threads = [threading.Thread(target=client, args=(eps,)) for eps in episodes]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    stored = {p.name: p for p in raw_files(tmp_path / "store")}
    assert len(stored) == 60
    for e in (e for eps in episodes for e in eps):
        assert stored[e.mcap.name].read_bytes() == e.mcap.read_bytes()
    assert sorted(j.episode_id for j in server.ingest.db.jobs()) == sorted(e.episode_id for eps in episodes for e in eps)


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


# ---- config and tokens --------------------------------------------------------------------------

def test_the_example_config_loads_and_its_test_token_is_the_documented_one():
    config = load_server_config(REPO / "configs" / "server.yaml")
    assert config.host == "127.0.0.1" and config.store == REPO / "server-store"
    assert [t.device for t in config.tokens] == ["local-test"]
    assert config.tokens[0].sha256 == token_hash("dw_local-test-token-not-a-secret")


@pytest.mark.parametrize("text,where", [
    ("tokens:\n  - {device: a, sha256: nothex}\n", "tokens[0].sha256"),
    ("tokens:\n  - {device: a/b, sha256: " + "a" * 64 + "}\n", "tokens[0].device"),
    ("port: 0\n", "port"),
    ("stor: x\n", "stor"),
])
def test_a_bad_config_is_one_line_naming_the_field(tmp_path, text, where):
    path = tmp_path / "server.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_server_config(path)
    assert where in str(info.value) and "\n" not in str(info.value)
    r = subprocess.run([sys.executable, "-m", "app.serve", "--config", str(path)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and where in r.stderr


def test_new_token_prints_a_token_once_with_its_config_line():
    r = subprocess.run([sys.executable, "-m", "app.serve", "--new-token", "mini-pc-07"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    token = r.stdout.split("config): ", 1)[1].split()[0]
    assert token.startswith("dw_") and len(token) > 40
    assert f'{{device: mini-pc-07, sha256: "{token_hash(token)}"}}' in r.stdout
    assert new_token_text("x") != new_token_text("x")
