"""Helpers shared by the upload tests (tests/test_ingest_*.py: the ingest server; tests/test_upload_*.py:
the uploader): real episode files, the ingest server under uvicorn on a loopback port, a minimal tus
client, and a TCP proxy that misbehaves on cue. Test modules import from here, never from each other;
the fixtures built on these are in tests/upload_fixtures.py."""
from __future__ import annotations

import base64
import hashlib
import http.client
import json
import random
import re
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from contract import topics
from contract.manifest import make_manifest, manifest_path, read_manifest, sha256_file, write_manifest
from contract.metadata import EpisodeMeta
from contract.samples import JpegImage
from contract.writer import EpisodeFileWriter
from recorder.episode import finish_episode, meta_dict
from trainer.ingest.config import ServerConfig, TokenEntry
from trainer.ingest.jobs import IngestDB
from trainer.ingest.tokens import token_hash
from trainer.store import RawStore
from uploader.client import Uploader
from uploader.config import UploadConfig

TOKEN = "dw_test-token-for-the-ingest-tests"
T0 = 1_780_000_000_000_000_000
MiB = 2**20
SESSION = "session-1"


# ---- episodes on disk ----------------------------------------------------------------------------

@dataclass
class Episode:
    episode_id: str
    mcap: Path
    json: Path

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.mcap.read_bytes()).hexdigest()


def episode_files(folder: Path, episode_id: str, size: int = 200_000, seed: int = 0) -> Episode:
    """A real episode file (contract writer, JPEG-typed frames of random bytes) and its manifest."""
    folder.mkdir(parents=True, exist_ok=True)
    meta = EpisodeMeta(episode_id, "human", ("right",), "pour", collector="ana", location="Main Cafeteria")
    path = folder / f"{episode_id}.mcap"
    w = EpisodeFileWriter(path, meta)
    rng = np.random.default_rng(seed)
    for i in range(max(1, size // 16_384)):
        w.write("/right/palm/thumb/image", JpegImage(rng.bytes(16_384), "right_palm_thumb"), T0 + i * 16_000_000, T0 + i * 16_000_000)
    sha, n = w.finish(1.0)
    stats = {t: s.summary(1.0) for t, s in w.stats.items()}
    write_manifest(manifest_path(path), make_manifest(path, meta_dict(meta), stats, sha, n, "complete", T0, T0 + 10**9))
    return Episode(episode_id, path, manifest_path(path))


def recorded_episode(root: Path, seq: int, size: int, session: str = SESSION) -> str:
    """A finished episode of about `size` bytes (random JPEG-sized frames) in a data root, as the
    recorder leaves it; its id."""
    eid = f"rig-20260101T000000Z-{seq:03d}"
    (root / session).mkdir(parents=True, exist_ok=True)
    meta = EpisodeMeta(episode_id=eid, embodiment="human", sides=("right",), task="pour", collector="alice",
                       location="Main Cafeteria", session=session, start_unix_ns=1_700_000_000_000_000_000 + seq)
    partial = root / session / f"{eid}.mcap.partial"
    w = EpisodeFileWriter(partial, meta)
    rng = random.Random(seq)
    t0, n = meta.start_unix_ns, max(1, size // 60_000)
    for k in range(n):
        t = t0 + k * 16_666_667
        w.write(topics.palm_image("right", "thumb"), JpegImage(rng.randbytes(60_000), "right_thumb"), t, t)
    finish_episode(w, partial, t0, t0 + n * 16_666_667, "complete")
    return eid


def sha_of(root: Path, eid: str) -> str:
    return read_manifest(root / SESSION / f"{eid}.json").sha256


def stored_files(store: Path) -> dict[str, str]:
    """episode id -> sha256 of the MCAP in the raw store, computed from the bytes."""
    return {e.episode_id: sha256_file(e.path) for e in RawStore(store).episodes()}


def raw_files(store: Path) -> list[Path]:
    return sorted((store / "raw").rglob("*.mcap")) if (store / "raw").exists() else []


def assert_nothing_stored(store: Path) -> None:
    assert raw_files(store) == []
    assert not any((store / "uploads").glob("*.bin")) if (store / "uploads").exists() else True
    if (store / "ingest.sqlite").exists():
        db = IngestDB(store)
        assert db.episodes("stored") == [] and db.jobs() == []
        db.close()


# ---- the ingest server (trainer/ingest) on a loopback port ---------------------------------------

def config_for(store: Path, **kw) -> ServerConfig:
    return ServerConfig(store=store, tokens=[TokenEntry("rig-1", token_hash(TOKEN))], min_free_bytes=0, **kw)


class LiveServer:
    """The real ingest app under uvicorn, in a thread, on a socket bound before it starts. Started on
    construction; stopped by stop() or on leaving a `with` block.

    `config`: the server's config, or only its store folder (then served to TOKEN, see config_for)."""

    def __init__(self, config: ServerConfig | Path, tls: tuple[Path, Path] | None = None, port: int = 0) -> None:
        # The server extra, imported here so that test modules that serve nothing load without it.
        import uvicorn

        from trainer.ingest.server import build_app

        self.config = config if isinstance(config, ServerConfig) else config_for(config)
        self.store = self.config.store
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

    def __enter__(self) -> LiveServer:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def ingest(self):
        return self.app.state.ingest


# ---- a minimal tus client ------------------------------------------------------------------------

def metadata(ep: Episode, role: str, override: dict | None = None) -> str:
    f = ep.json if role == "manifest" else ep.mcap
    fields = {"episode_id": ep.episode_id, "role": role, "sha256": hashlib.sha256(f.read_bytes()).hexdigest(),
              "filename": f.name, "collector": "ana", "location": "Main Cafeteria", "task": "pour"} | (override or {})
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in fields.items())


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


def resume(port: int, url: str, data: bytes) -> dict:
    offset = int(call(port, "HEAD", url)[1]["upload-offset"])
    status, h, body = patch(port, url, offset, data[offset:], hashlib.sha256(data[offset:]).digest())
    assert status == 204, body
    return h


def state(port: int, episode_id: str) -> dict:
    status, _, body = call(port, "GET", f"/episodes/{episode_id}")
    return json.loads(body) if status == 200 else {"status": status, "text": body.decode()}


def settled(upload) -> bool:
    return upload.write_lock is not None and not upload.write_lock.locked()


def wait_until(predicate, what: str, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, f"gave up waiting for {what}"
        time.sleep(0.02)


# ---- the uploader ----------------------------------------------------------------------------------

def upload_config(tmp_path: Path, url: str, token: str = TOKEN, **kw) -> UploadConfig:
    """An uploader config for tests: short timeouts and back-off, its token in tmp_path/token."""
    token_file = tmp_path / "token"
    token_file.write_text(token + "\n")
    token_file.chmod(0o600)
    fast = dict(chunk_mib=1, connect_timeout_s=2, read_timeout_s=1.0, backoff_base_s=0.05, backoff_max_s=0.3,
                scan_interval_s=0.2, poll_interval_s=0.05, min_free_gib=0, pause_while_recording=False)
    c = UploadConfig(server_url=url, token_file=token_file, **(fast | kw))
    c.validate()
    return c


def wait_for(predicate, timeout: float):
    """The predicate's first true value, polled; its last value when `timeout` passes."""
    deadline = time.monotonic() + timeout
    while not (value := predicate()) and time.monotonic() < deadline:
        time.sleep(0.02)
    return value


def run(uploader: Uploader, timeout: float = 30.0) -> None:
    """Start the uploader, wait until it has nothing left to do, stop it."""
    uploader.start()
    try:
        assert uploader.wait_idle(timeout), uploader.state()
    finally:
        uploader.stop()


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
        self.plain_tus = False  # ...and no GET /episodes (404) nor our OPTIONS marker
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
                if self.plain_tus:  # same length, so the counts stay true
                    data = data.replace(b"GET /episodes/", b"GET /episodez/")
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
                if self.hide_checksum or self.plain_tus:
                    data = data.replace(b"expiration,checksum", b"expiration,xxxxxxxx")
                if self.plain_tus:  # none of our headers: dexwild-episodes, dexwild-episode-state, -sha256
                    data = re.sub(rb"(?i)dexwild-episode[a-z0-9-]*: [^\r]*\r\n", b"x-other-header: 1\r\n", data)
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
