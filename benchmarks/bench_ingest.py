"""Ingest server benchmark: uploading episodes over loopback through our tus server, against a plain
HTTP PUT of the same bytes on the same server stack (FastAPI/Starlette under uvicorn, a PUT route
added here that streams the body to a file and fsyncs it).

Prints, per variant: MB/s over the whole set (for tus: from an episode's first request to its
`stored` answer, so verification and the move into the raw store are included), the ratio to PUT,
the server's CPU seconds per GB (its process and its hashing child; and the kernel's share) and the
client's; then the time from the last byte sent to the `stored` answer for one large episode, both normally and after a
server restart mid-upload (when the sha256 must be read back from disk).

The variants take turns episode by episode, in a shuffled order, and each round's ratio compares the
same episodes: on the 2-core virtual machine this was written on, the kernel's cost of writing to
fresh pages swings several-fold within seconds, which decided whole-run comparisons by chance.

    .venv/bin/python benchmarks/bench_ingest.py [--episodes 20] [--episode-mb 50] [--big-mb 500]
        [--chunk-mb N (default: the uploader's chunk_mib)] [--http httptools|h11] [--repeat 3] [--dir /tmp]

The tus variants use our uploader's client (uploader/tus.py) exactly as `dexwild upload` sends an
episode (manifest, MCAP, then the server's word that it is stored), with and without per-chunk
sha256 checksums (`chunk_checksum`, off by default); the PUT baseline is http.client streaming the
same files. Client CPU is this process's. The last-byte timing uses a minimal client. httptools (the server extra's HTTP parser, which `dexwild serve` uses) is the default;
`--http h11` measures uvicorn's pure-Python parser.
"""
from __future__ import annotations

import argparse
import base64
import hashlib
import http.client
import json
import os
import random
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import psutil
from fastapi import Request  # module level: FastAPI resolves the PUT route's annotations here
from fastapi.responses import Response

from uploader.config import UploadConfig

REPO = Path(__file__).resolve().parent.parent
TOKEN = "dw_bench-token"
MB = 1_000_000
BLOCK = 1 << 20
PUT, CHECKSUM, DEFAULT = "PUT (baseline)", "tus, chunk_checksum: true", "tus (default)"


# ---- the server process: the ingest app plus a plain PUT route ----------------------------------

def serve(store: Path, port: int, http_impl: str) -> None:
    import uvicorn

    from trainer.ingest.config import ServerConfig, TokenEntry
    from trainer.ingest.server import build_app
    from trainer.ingest.tokens import token_hash

    app = build_app(ServerConfig(store=store, port=port, tokens=[TokenEntry("bench", token_hash(TOKEN))], min_free_bytes=0))
    put_dir = store / "put"
    put_dir.mkdir(parents=True, exist_ok=True)

    async def put(request: Request, name: str) -> Response:
        # The baseline: the body streamed to a file, fsynced, answered. No protocol, no verification.
        fd = os.open(put_dir / name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        try:
            async for piece in request.stream():
                os.write(fd, piece)
            os.fsync(fd)
        finally:
            os.close(fd)
        return Response(status_code=204)

    app.add_api_route("/put/{name}", put, methods=["PUT"])
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", http=http_impl, access_log=False)


class ServerProcess:
    def __init__(self, store: Path, http_impl: str) -> None:
        self.store, self.http_impl = store, http_impl
        self.proc: subprocess.Popen | None = None
        self.port = 0

    def start(self) -> ServerProcess:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        env = dict(os.environ)
        self.proc = subprocess.Popen([sys.executable, __file__, "--serve", str(self.store), str(self.port), self.http_impl],
                                     cwd=REPO, env=env)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if request(self.port, "OPTIONS", "/files/")[0] == 204:
                    return self
            except OSError:
                time.sleep(0.05)
        raise SystemExit("the benchmark server did not start")

    def cpu_s(self) -> tuple[float, float]:
        """(user, kernel) CPU seconds of the server so far: its process and the children it runs (the
        hashing process). A child's time counts while it lives; it lives as long as the server."""
        proc = psutil.Process(self.proc.pid)
        user = kernel = 0.0
        for p in [proc, *proc.children(recursive=True)]:
            try:
                t = p.cpu_times()
            except psutil.NoSuchProcess:
                continue
            user, kernel = user + t.user, kernel + t.system
        return user, kernel

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(30)


# ---- a minimal client ----------------------------------------------------------------------------

def request(port: int, method: str, path: str, body=None, headers: dict | None = None,
            conn: http.client.HTTPConnection | None = None) -> tuple[int, dict[str, str], bytes, float]:
    """(status, headers, body, seconds from the last body byte sent to the answer)."""
    own = conn is None
    conn = conn or http.client.HTTPConnection("127.0.0.1", port, timeout=600, blocksize=BLOCK)
    h = {"Tus-Resumable": "1.0.0", "Authorization": f"Bearer {TOKEN}"} | (headers or {})
    try:
        conn.request(method, path, body=body, headers=h)
        sent = time.perf_counter()
        r = conn.getresponse()
        out = r.status, {k.lower(): v for k, v in r.getheaders()}, r.read(), time.perf_counter() - sent
        return out
    finally:
        if own:
            conn.close()


def file_blocks(path: Path, start: int, length: int):
    with open(path, "rb") as f:
        f.seek(start)
        left = length
        while left:
            block = f.read(min(BLOCK, left))
            left -= len(block)
            yield block


def metadata(episode_id: str, role: str, path: Path, sha: str) -> str:
    fields = {"episode_id": episode_id, "role": role, "sha256": sha, "filename": path.name,
              "collector": "bench", "location": "loopback", "task": "upload"}
    return ",".join(f"{k} {base64.b64encode(v.encode()).decode()}" for k, v in fields.items())


def tus_send(port: int, conn, episode_id: str, role: str, path: Path, sha: str, chunk: int, checksum: bool,
             stop_before_last: bool = False) -> tuple[str, dict[str, str], float]:
    """Create and PATCH one file; returns (upload url, last answer's headers, last-byte-to-answer seconds)."""
    size = path.stat().st_size
    status, h, body, _ = request(port, "POST", "/files/", headers={"Upload-Length": str(size),
                                 "Upload-Metadata": metadata(episode_id, role, path, sha)}, conn=conn)
    assert status == 201, (status, body)
    url = h["location"]
    return url, *tus_resume(port, conn, url, path, 0, chunk, checksum, stop_before_last)


def tus_resume(port: int, conn, url: str, path: Path, offset: int, chunk: int, checksum: bool,
               stop_before_last: bool = False) -> tuple[dict[str, str], float]:
    size = path.stat().st_size
    h: dict[str, str] = {}
    wait = 0.0
    while offset < size:
        n = min(chunk, size - offset)
        if stop_before_last and offset + n >= size:
            break
        headers = {"Content-Type": "application/offset+octet-stream", "Upload-Offset": str(offset), "Content-Length": str(n)}
        if checksum:  # the client hashes the chunk before sending it, as ours does
            digest = hashlib.sha256()
            for block in file_blocks(path, offset, n):
                digest.update(block)
            headers["Upload-Checksum"] = "sha256 " + base64.b64encode(digest.digest()).decode()
        status, h, body, wait = request(port, "PATCH", url, file_blocks(path, offset, n), headers, conn=conn)
        assert status == 204, (status, body)
        offset = int(h["upload-offset"])
    return h, wait


# ---- episodes ------------------------------------------------------------------------------------

def make_episode(folder: Path, episode_id: str, size: int, seed: int) -> tuple[Path, Path, str]:
    """A real episode (contract writer; 256 KB frames of random bytes, which JPEG data resembles)."""
    from contract.manifest import make_manifest, manifest_path, write_manifest
    from contract.metadata import EpisodeMeta
    from contract.samples import JpegImage
    from contract.writer import EpisodeFileWriter
    from recorder.episode import meta_dict

    meta = EpisodeMeta(episode_id, "human", ("right",), "upload", collector="bench", location="loopback")
    path = folder / f"{episode_id}.mcap"
    w = EpisodeFileWriter(path, meta, fsync_seconds=3600)
    rng = np.random.default_rng(seed)
    t0 = 1_780_000_000_000_000_000
    for i in range(max(1, size // 262_144)):
        w.write("/right/palm/thumb/image", JpegImage(rng.bytes(262_144), "right_palm_thumb"), t0 + i * 16_000_000, t0 + i * 16_000_000)
    sha, n = w.finish(1.0)
    topics = {t: s.summary(1.0) for t, s in w.stats.items()}
    write_manifest(manifest_path(path), make_manifest(path, meta_dict(meta), topics, sha, n, "complete", t0, t0 + 10**9))
    return path, manifest_path(path), sha


def sha256_alone(paths: list[Path]) -> str:
    """What the verification's sha256 costs on this CPU by itself (the files are in the page cache)."""
    c0, t0, n = time.process_time(), time.perf_counter(), 0
    for path in paths:
        with open(path, "rb") as f:
            hashlib.file_digest(f, "sha256")
        n += path.stat().st_size
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    return f"sha256 alone of these {n / 1e9:.2f} GB: {n / wall / 1e9:.2f} GB/s, {cpu / (n / 1e9):.2f} CPU-s/GB"


def sha_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ---- the runs ------------------------------------------------------------------------------------

@dataclass
class Tally:
    """What one variant has cost so far: seconds, server user and kernel CPU, client CPU, bytes."""

    wall: float = 0.0
    server_user: float = 0.0
    server_kernel: float = 0.0
    client: float = 0.0
    bytes: int = 0

    def per_gb(self, x: float) -> float:
        return x / (self.bytes / 1e9)

    def rate(self) -> float:
        return self.bytes / self.wall / MB


def timed(server: ServerProcess, tally: Tally, send) -> None:
    """Run send() (which returns the bytes it sent) and add its costs to the tally."""
    (u0, k0), t0, c0 = server.cpu_s(), time.perf_counter(), time.process_time()
    n = send()
    (u1, k1) = server.cpu_s()
    tally.wall += time.perf_counter() - t0
    tally.client += time.process_time() - c0
    tally.server_user += u1 - u0
    tally.server_kernel += k1 - k0
    tally.bytes += n


def put_episode(server: ServerProcess, conn: http.client.HTTPConnection, episode, tag: str) -> int:
    """The baseline: the manifest and the MCAP PUT as two new files (an upload server stores each
    upload as a new file; rewriting the same files each run made the baseline up to twice as fast
    here, as this machine allocates fresh pages far more slowly than it reuses a truncated file's)."""
    mcap, manifest, _ = episode
    total = 0
    for f in (manifest, mcap):
        size = f.stat().st_size
        status, _, body, _ = request(server.port, "PUT", f"/put/{tag}-{f.name}", file_blocks(f, 0, size),
                                     {"Content-Length": str(size)}, conn=conn)
        assert status == 204, (status, body)
        total += size
    return total


def tus_episode(client, episode, tag: str) -> int:
    """Our uploader's tus client (uploader/tus.py), as `dexwild upload` sends an episode: manifest,
    MCAP, and the server's word that it is stored (verified): in the last PATCH's answer, or else
    from GET /episodes/<id>."""
    from uploader.source import Source

    mcap, manifest, sha = episode
    episode_id = f"{mcap.stem}-{tag}"
    m_copy = _renamed_manifest(manifest, episode_id)
    total = 0
    for role, path, digest in (("manifest", m_copy, sha_of(m_copy)), ("mcap", _linked(mcap, episode_id), sha)):
        with Source(path) as source:
            length = source.size()
            meta = {"episode_id": episode_id, "role": role, "sha256": digest, "filename": path.name,
                    "collector": "bench", "location": "loopback", "task": "upload"}
            # As the uploader does: the manifest's bytes go with its POST (creation-with-upload).
            created = client.create(length, meta, source if role == "manifest" else None)
            word = created.word if created.offset == length else client.upload(created.url, source, length, new=True)
        total += length
    if word is None or word.state != "stored" or word.sha256 != sha:
        assert (client.episode(episode_id) or {}).get("state") == "stored", episode_id
    return total


def run_round(server: ServerProcess, episodes, chunk: int, k: int, tallies: dict[str, Tally]) -> None:
    """One pass over the episodes: each episode is sent by every variant in a shuffled order before
    the next episode, so that the machine's slow and fast moments (here: how fast the kernel finds
    fresh pages, which swings several-fold within seconds) fall on all variants alike."""
    from uploader.tus import TusClient

    rng = random.Random(k)
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=600, blocksize=BLOCK)
    base = f"http://127.0.0.1:{server.port}"
    clients = {True: TusClient(base, TOKEN, chunk_bytes=chunk, chunk_checksum=True),
               False: TusClient(base, TOKEN, chunk_bytes=chunk, chunk_checksum=False)}
    sends = {PUT: lambda ep: put_episode(server, conn, ep, f"r{k}"),
             CHECKSUM: lambda ep: tus_episode(clients[True], ep, f"ck{k}"),
             DEFAULT: lambda ep: tus_episode(clients[False], ep, f"r{k}")}
    # Each turn opens its own connection: the others' turns take longer than uvicorn keeps an idle
    # one open (5 s) when episodes are large.
    closers = {PUT: conn.close, CHECKSUM: clients[True].close, DEFAULT: clients[False].close}
    try:
        for ep in episodes:
            for name in rng.sample(list(sends), len(sends)):
                closers[name]()
                timed(server, tallies[name], lambda: sends[name](ep))
    finally:
        conn.close()
        for c in clients.values():
            c.close()


def _linked(mcap: Path, episode_id: str) -> Path:
    """The same bytes under the episode's file name (a hard link: no copy)."""
    dest = mcap.parent / "runs" / f"{episode_id}.mcap"
    dest.parent.mkdir(exist_ok=True)
    if not dest.exists():
        os.link(mcap, dest)
    return dest


def _renamed_manifest(manifest: Path, episode_id: str) -> Path:
    """The manifest of the same bytes under a new episode id, so each run stores its own episodes."""
    data = json.loads(manifest.read_text())
    data["episode_id"], data["file"] = episode_id, f"{episode_id}.mcap"
    dest = manifest.parent / "runs" / f"{episode_id}.json"
    dest.parent.mkdir(exist_ok=True)
    dest.write_text(json.dumps(data))
    return dest


def last_byte_to_stored(server: ServerProcess, big, chunk: int, restart: bool) -> float:
    """Seconds from the last byte of the last PATCH sent to its answer, which comes once the episode
    is verified and stored (the answer says `stored`; GET /episodes/<id> confirms it)."""
    mcap, manifest, sha = big
    episode_id = f"{mcap.stem}-{'restart' if restart else 'plain'}"
    m_copy = _renamed_manifest(manifest, episode_id)
    path = _linked(mcap, episode_id)
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=600, blocksize=BLOCK)
    tus_send(server.port, conn, episode_id, "manifest", m_copy, sha_of(m_copy), chunk, True)
    url, h, wait = tus_send(server.port, conn, episode_id, "mcap", path, sha, chunk, True, stop_before_last=restart)
    conn.close()
    if restart:  # the running sha256 is lost with the process: completion reads the file back
        server.stop()
        server.start()
        offset = int(request(server.port, "HEAD", url)[1]["upload-offset"])
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=600, blocksize=BLOCK)
        h, wait = tus_resume(server.port, conn, url, path, offset, chunk, True)
        conn.close()
    assert h.get("dexwild-episode-state") == "stored", h
    status, _, body, _ = request(server.port, "GET", f"/episodes/{episode_id}")
    assert status == 200 and json.loads(body)["state"] == "stored"
    return wait


def report(rounds: list[dict[str, Tally]]) -> None:
    """Medians over the rounds; each round's ratio to PUT comes from the same episodes' times."""
    def med(name: str, f) -> float:
        return float(np.median([f(r[name]) for r in rounds]))

    ratios = {name: [r[name].rate() / r[PUT].rate() for r in rounds] for name in (PUT, CHECKSUM, DEFAULT)}
    print(f"{'variant':26s} {'MB/s':>6s} {'x PUT':>6s} {'server CPU-s/GB':>16s} {'(kernel)':>9s} {'client CPU-s/GB':>16s}"
          f"   (median of {len(rounds)} rounds)")
    for name in (PUT, CHECKSUM, DEFAULT):
        print(f"{name:26s} {med(name, Tally.rate):6.0f} {float(np.median(ratios[name])):6.2f} "
              f"{med(name, lambda t: t.per_gb(t.server_user + t.server_kernel)):16.2f} "
              f"{med(name, lambda t: t.per_gb(t.server_kernel)):9.2f} {med(name, lambda t: t.per_gb(t.client)):16.2f}")
    print(f"{DEFAULT} per round: " + " ".join(f"{x:.2f}" for x in ratios[DEFAULT]) + " x PUT")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--episode-mb", type=float, default=50)
    p.add_argument("--big-mb", type=float, default=500)
    p.add_argument("--chunk-mb", type=float, default=UploadConfig.chunk_mib * 2**20 / MB,
                   help="PATCH size; default: the uploader's (chunk_mib)")
    p.add_argument("--http", default="httptools", choices=["h11", "httptools"])
    p.add_argument("--repeat", type=int, default=3, help="rounds over the episodes (the median is printed)")
    p.add_argument("--dir", default=tempfile.gettempdir())
    p.add_argument("--serve", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.serve:
        serve(Path(args.serve[0]), int(args.serve[1]), args.serve[2])
        return
    root = Path(tempfile.mkdtemp(prefix="bench-ingest-", dir=args.dir))
    chunk = int(args.chunk_mb * MB)
    try:
        t = time.perf_counter()
        (root / "rec").mkdir()
        episodes = [make_episode(root / "rec", f"bench-20260101T000000Z-{i:03d}", int(args.episode_mb * MB), i)
                    for i in range(args.episodes)]
        big = make_episode(root / "rec", "bench-20260101T000000Z-big", int(args.big_mb * MB), 999)
        gb = sum(e[0].stat().st_size for e in episodes) / 1e9
        print(f"episodes: {args.episodes} x {args.episode_mb:g} MB ({gb:.2f} GB) + one of {args.big_mb:g} MB, "
              f"made in {time.perf_counter() - t:.1f} s; chunk {args.chunk_mb:g} MB; parser {args.http}; "
              f"{os.cpu_count()} cores")
        print(sha256_alone([e[0] for e in episodes]))
        server = ServerProcess(root / "store", args.http).start()
        try:
            rounds: list[dict[str, Tally]] = []
            for k in range(args.repeat):
                os.sync()  # what earlier work left dirty is not written back on this round's time
                tallies = {name: Tally() for name in (PUT, CHECKSUM, DEFAULT)}
                run_round(server, episodes, chunk, k, tallies)
                rounds.append(tallies)
                # Each round starts from the same disk (stored gigabytes left to pile up slowed later
                # writes by a third here).
                shutil.rmtree(root / "store" / "raw", ignore_errors=True)
                for f in (root / "store" / "put").iterdir():
                    f.unlink()
            report(rounds)
            plain = last_byte_to_stored(server, big, chunk, restart=False)
            print(f"{args.big_mb:g} MB episode, last byte sent -> 'stored' answer: {plain * 1000:.0f} ms")
            after = last_byte_to_stored(server, big, chunk, restart=True)
            print(f"  the same after a server restart mid-upload (sha256 read back from disk): {after * 1000:.0f} ms")
        finally:
            server.stop()
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
