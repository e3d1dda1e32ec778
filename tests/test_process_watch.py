"""From upload to dataset without a command typed (docs/UPLOAD.md, "From upload to dataset"): simulated
episodes sent by the real uploader to the real ingest server on loopback, turned into datasets by
`dexwild process --watch` in real processes, one of them SIGKILLed mid-run; the job table, the raw
store and the datasets checked against an uninterrupted `dexwild process` of the same files."""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zarr

from app.cli import main as cli_main
from app.config import load_rig_config
from app.wiring import simulate_rig
from contract.manifest import sha256_file
from recorder.store import EpisodeStore
from tests.conftest import CONFIGS, REPO
from tests.helpers import dexwild
from trainer.ingest.jobs import EpisodeRecord, IngestDB
from trainer.ingest.watch import ProcessingBusy, StoreLock, WatchConfig, Watcher, run_batch
from trainer.process.config import ProcessConfig
from trainer.process.dataset import Dataset
from trainer.process.runner import process_store
from trainer.store import RawStore
from uploader.client import Uploader
from uploader.config import UploadConfig

uvicorn = pytest.importorskip("uvicorn")  # the server extra
from trainer.ingest.config import ServerConfig, TokenEntry  # noqa: E402
from trainer.ingest.server import build_app  # noqa: E402
from trainer.ingest.tokens import token_hash  # noqa: E402

TOKEN = "dw_" + "c3" * 20


# ---- episodes, the server, the uploader, the watcher ----------------------------------------------

@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """A recorder's data folder with 3 short simulated single-hand episodes (all kept by processing)."""
    root = tmp_path_factory.mktemp("recorded")
    simulate_rig(load_rig_config(CONFIGS / "sim-single.yaml", root), 3, 2.5)
    return root


class LiveServer:
    """The real ingest app under uvicorn in a thread, on a loopback socket bound before it starts."""

    def __init__(self, store: Path) -> None:
        config = ServerConfig(store=store, tokens=[TokenEntry("rig-1", token_hash(TOKEN))], min_free_bytes=0)
        self.app = build_app(config)
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{sock.getsockname()[1]}"
        self.uv = uvicorn.Server(uvicorn.Config(self.app, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.uv.run, kwargs={"sockets": [sock]}, daemon=True)
        self.thread.start()
        assert wait_for(lambda: self.uv.started or not self.thread.is_alive(), 20) and self.uv.started

    def stop(self) -> None:
        self.uv.should_exit = True
        self.thread.join(20)


def upload_all(data: Path, url: str, tmp_path: Path) -> None:
    """The real client, until it has nothing left to do (every episode verified, or deleted)."""
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    token.chmod(0o600)
    config = UploadConfig(server_url=url, token_file=token, chunk_mib=4, backoff_base_s=0.05, backoff_max_s=0.3,
                          scan_interval_s=0.2, poll_interval_s=0.05, min_free_gib=0, pause_while_recording=False)
    config.validate()
    up = Uploader(data, config)
    up.start()
    try:
        assert up.wait_idle(60), up.state()
        assert up.state().failed == 0, up.state()
    finally:
        up.stop()


def wait_for(predicate, timeout: float, every: float = 0.02):
    """The predicate's first true value, polled; its last value when `timeout` passes."""
    deadline = time.monotonic() + timeout
    while not (value := predicate()) and time.monotonic() < deadline:
        time.sleep(every)
    return value


def start_watcher(store: Path, log: Path) -> subprocess.Popen:
    """`dexwild process --watch` in its own process, its output into `log` (no pipe to fill)."""
    with open(log, "ab") as out:
        return subprocess.Popen([sys.executable, "-m", "app", "process", "--store", str(store), "--watch",
                                 "--interval", "0.5", "--workers", "0"], cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
                                env=os.environ | {"PYTHONUNBUFFERED": "1"})


def jobs_of(store: Path) -> list[tuple[str, str, str, int]]:
    db = IngestDB(store)
    try:
        return [(j.episode_id, j.kind, j.state, j.attempts) for j in db.jobs()]
    finally:
        db.close()


def all_settled(store: Path) -> bool:
    jobs = jobs_of(store)
    return bool(jobs) and all(state in ("done", "failed") for _, _, state, _ in jobs)


def contents(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """A dataset store's attributes and every array in it, by path."""
    root = zarr.open_group(str(path), mode="r")
    return dict(root.attrs), {name: m[:] for name, m in root.members(max_depth=None) if isinstance(m, zarr.Array)}


def assert_same_datasets(got: Path, want: Path) -> None:
    names = sorted(p.name for p in got.glob("*.zarr"))
    assert names == sorted(p.name for p in want.glob("*.zarr")) and names, (names, list(want.iterdir()))
    assert not [p.name for p in got.iterdir() if not p.name.endswith(".zarr") and p.name != ".builds"]  # no side names left
    # and of the builds, only those the links name (nobody reads the older ones here)
    builds = sorted(b.name for b in (got / ".builds").iterdir() if not b.name.endswith(".lock"))
    assert builds == sorted(os.readlink(got / n).split("/")[-1] for n in names)
    for name in names:
        (attrs_g, arrays_g), (attrs_w, arrays_w) = contents(got / name), contents(want / name)
        assert attrs_g == attrs_w
        assert sorted(arrays_g) == sorted(arrays_w)
        for k in arrays_w:
            assert arrays_g[k].dtype == arrays_w[k].dtype and np.array_equal(arrays_g[k], arrays_w[k]), f"{name}/{k}"


# ---- the whole path ------------------------------------------------------------------------------

def test_uploads_reach_the_datasets_through_a_watcher_killed_mid_run(recorded, tmp_path, capsys):
    data, store, log = tmp_path / "data", tmp_path / "store", tmp_path / "watch.log"
    shutil.copytree(recorded, data)
    local = {e.manifest.episode_id: e.episode_file for e in EpisodeStore(data).episodes()}
    ids = sorted(local)
    assert len(ids) == 3
    server = LiveServer(store)
    killed = watcher = None
    try:
        upload_all(data, server.url, tmp_path)
        # In the raw store byte for byte, each with one queued job.
        assert {e.episode_id: sha256_file(e.path) for e in RawStore(store).episodes()} == \
            {eid: sha256_file(f) for eid, f in local.items()}
        assert sorted(jobs_of(store)) == [(eid, "process", "queued", 0) for eid in ids]

        # A watcher SIGKILLed as soon as its run has cached the first episode: mid-run.
        killed = start_watcher(store, log)
        work = store / "work"
        first = wait_for(lambda: sorted(work.glob("*/*.json")), 120)
        killed.send_signal(signal.SIGKILL)
        killed.wait(20)
        assert first, log.read_text()
        assert [state for _, _, state, _ in jobs_of(store)] == ["running"] * 3, log.read_text()  # one batch, cut off
        assert not list((store / "datasets").glob("*.zarr"))
        done_before = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in work.glob("*/*.json")}

        # The next watcher takes the jobs back, redoes the batch, finishes every job once.
        watcher = start_watcher(store, log)
        assert wait_for(lambda: all_settled(store), 120, every=0.2), log.read_text()
        assert sorted(jobs_of(store)) == [(eid, "process", "done", 2) for eid in ids]
        text = log.read_text()
        assert "3 jobs left running by an earlier watcher queued again" in text
        assert f"batch of 3 jobs (3 process, 0 remove): processed {3 - len(done_before)}, from the cache " \
               f"{len(done_before)}; 3 kept" in text, text
        # What the killed run finished was not done again (the same cache record, untouched).
        assert {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in done_before} == done_before

        # One processor per store: a second watcher, and a one-off run, are refused in one line.
        r = dexwild("process", "--store", str(store), "--watch", "--workers", "0")
        assert r.returncode == 1 and "is processing this store" in r.stderr, r.stdout + r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
        assert cli_main(["process", "--store", str(store), "--workers", "0", "--no-progress"]) == 1
        assert "dexwild process --watch (pid " in capsys.readouterr().err

        # The datasets equal those of an uninterrupted `dexwild process` of the same raw files.
        ref = tmp_path / "ref"
        shutil.copytree(store / "raw", ref / "raw")
        assert cli_main(["process", "--store", str(ref), "--workers", "0", "--no-progress"]) == 0
        assert "processed 3 episodes (0 unchanged, from the cache): 3 kept" in capsys.readouterr().out
        assert_same_datasets(store / "datasets", ref / "datasets")
        assert Dataset(store / "datasets" / "human-right.zarr").attrs["episode_ids"] == ids
        assert all(eid in (store / "report" / "report.html").read_text() for eid in ids)

        # Deleted on the device after upload: out of the datasets at the watcher's next run.
        EpisodeStore(data).trash(ids[0])
        upload_all(data, server.url, tmp_path)
        assert wait_for(lambda: all_settled(store) and len(jobs_of(store)) == 4, 120, every=0.2), log.read_text()
        assert jobs_of(store)[-1] == (ids[0], "remove", "done", 1)
        assert Dataset(store / "datasets" / "human-right.zarr").attrs["episode_ids"] == ids[1:]
        gone = [p for p in (ref / "raw").rglob(f"{ids[0]}.*")]
        for p in gone:
            p.unlink()
        process_store(ref, ProcessConfig(), workers=0, progress=False)
        assert_same_datasets(store / "datasets", ref / "datasets")

        # SIGTERM while idle: it stops at once, cleanly, and frees the store.
        watcher.send_signal(signal.SIGTERM)
        assert watcher.wait(30) == 0, log.read_text()
        assert log.read_text().rstrip().endswith("stopped")
        lock = StoreLock(store, "test")
        lock.acquire()
        lock.release()
    finally:
        for p in (watcher, killed):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait(20)
        server.stop()

    # The last episodes of a dataset gone: the dataset goes too (no stale training data).
    for p in list((ref / "raw").rglob("*.mcap")) + list((ref / "raw").rglob("*.json")):
        p.unlink()
    summary = process_store(ref, ProcessConfig(), workers=0, progress=False)
    assert summary.datasets == [] and list((ref / "datasets").iterdir()) == []


# ---- jobs that cannot be done: retried, then failed with the reason -------------------------------

def stored_row(store: Path, db: IngestDB, episode_id: str) -> None:
    """An episode the job table says is stored (its `process` job queued) whose files are not in raw/."""
    (store / "raw").mkdir(parents=True, exist_ok=True)
    db.set_episode(EpisodeRecord(episode_id, "stored", "ab" * 32, 10, "", "", f"raw/a/b/c/{episode_id}.mcap",
                                 "a", "b", "c", "rig-1", time.time()), job_kind="process")


def test_failed_run_is_retried_then_failed_with_its_reason(tmp_path):
    store = tmp_path / "store"
    db = IngestDB(store)
    stored_row(store, db, "ep-1")
    (store / "datasets").write_text("a file where the datasets folder goes")  # every run fails: a real OSError
    watch = WatchConfig(max_attempts=3)
    for attempt in (1, 2):
        outcome = run_batch(store, db, ProcessConfig(), watch)
        assert outcome.summary is None and "FileExistsError" in outcome.error and outcome.retried
        [job] = db.jobs()
        assert (job.state, job.attempts) == ("queued", attempt) and "the processing run failed" in job.error
    outcome = run_batch(store, db, ProcessConfig(), watch)
    [job] = db.jobs()
    assert job.state == "failed" and job.error.endswith("(gave up after 3 attempts)") and "FileExistsError" in job.error
    assert "\n" not in job.error and outcome.failed == {job.job_id: job.error}
    assert run_batch(store, db, ProcessConfig(), watch) is None  # nothing queued: no run
    db.close()


def test_job_for_an_episode_missing_from_the_raw_store_says_so(tmp_path):
    store = tmp_path / "store"
    db = IngestDB(store)
    stored_row(store, db, "ep-2")
    outcome = run_batch(store, db, ProcessConfig(), WatchConfig(max_attempts=1))
    [job] = db.jobs()
    assert outcome.summary is not None and job.state == "failed"
    assert job.error.startswith("episode ep-2 is stored but the run did not find it: no manifest of it in raw/")
    # A remove job for an episode not in raw/ (moved to deleted/) is what the run achieves: done.
    db.set_episode(EpisodeRecord("ep-3", "deleted", "", 0, "", "", "deleted/x.mcap", "", "", "", "rig-1", time.time()),
                   job_kind="remove")
    assert run_batch(store, db, ProcessConfig(), WatchConfig()).done
    assert db.jobs()[-1].state == "done"
    db.close()


def test_job_whose_watcher_died_in_every_attempt_is_failed_not_run(tmp_path):
    store = tmp_path / "store"
    db = IngestDB(store)
    stored_row(store, db, "ep-4")
    for _ in range(2):  # what two watchers that died mid-run leave behind, as the next one finds it
        assert db.claim_all()
        assert db.requeue_running() == 1
    outcome = run_batch(store, db, ProcessConfig(), WatchConfig(max_attempts=2))
    [job] = db.jobs()
    assert outcome.summary is None and not (store / "report").exists()  # no run for it
    assert (job.state, job.error) == ("failed", "the processing run ended without an answer in each of 2 attempts")
    assert outcome.failed == {job.job_id: job.error} and "failed 1" in outcome.line()
    db.close()


# ---- signals: finish the run, or abandon it -------------------------------------------------------

def signal_when(work: Path, cached: int, lines: list[str], abandon: bool) -> threading.Thread:
    """Once `cached` episodes of the run are in the cache: SIGTERM to this process (the watcher runs in
    the main thread), and with `abandon` a second one after the first was taken."""
    def go() -> None:
        assert wait_for(lambda: len(list(work.glob("*/*.json"))) >= cached, 120)
        os.kill(os.getpid(), signal.SIGTERM)
        if abandon:  # two signals before the handler runs would count as one
            assert wait_for(lambda: any("finishing this run" in line for line in lines), 30)
            os.kill(os.getpid(), signal.SIGTERM)
    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t


def test_sigterm_finishes_the_run_and_a_second_one_abandons_it(recorded, tmp_path):
    store = tmp_path / "store"
    assert len(RawStore(store).import_recorder_data(recorded).imported) == 3
    db = IngestDB(store)
    for ep in RawStore(store).episodes():
        db.set_episode(EpisodeRecord(ep.episode_id, "stored", ep.manifest.sha256, ep.manifest.bytes, "", "",
                                     str(ep.path.relative_to(store)), "", "", "", "", time.time()), job_kind="process")
    watch, work = WatchConfig(interval_s=0.2), store / "work"
    handler = signal.getsignal(signal.SIGTERM)

    lines: list[str] = []
    t = signal_when(work, 1, lines, abandon=True)
    assert Watcher(store, ProcessConfig(), watch, out=lines.append).run() == 130
    t.join(5)
    assert "abandoned the run; its 3 jobs are queued again" in lines, lines
    assert [(j.state, j.attempts) for j in db.jobs()] == [("queued", 1)] * 3
    assert not list((store / "datasets").glob("*.zarr"))
    cached = len(list(work.glob("*/*.json")))

    lines = []
    t = signal_when(work, cached + 1, lines, abandon=False)
    assert Watcher(store, ProcessConfig(), watch, out=lines.append).run() == 0
    t.join(5)
    assert any(line.startswith("SIGTERM: finishing this run") for line in lines), lines
    assert any(line.startswith(f"batch of 3 jobs (3 process, 0 remove): processed {3 - cached}, from the cache "
                               f"{cached}; 3 kept") for line in lines), lines
    assert lines[-1] == "stopped" and [(j.state, j.attempts) for j in db.jobs()] == [("done", 2)] * 3
    assert len(Dataset(store / "datasets" / "human-right.zarr").attrs["episode_ids"]) == 3
    assert signal.getsignal(signal.SIGTERM) is handler  # put back as it was
    db.close()


# ---- the command ---------------------------------------------------------------------------------

def test_watch_flags_refused_in_one_line(tmp_path, capsys):
    (tmp_path / "raw").mkdir()
    assert cli_main(["process", "--store", str(tmp_path), "--interval", "2"]) == 2
    assert "--interval goes with --watch" in capsys.readouterr().err
    assert cli_main(["process", "--store", str(tmp_path / "nowhere"), "--watch"]) == 2
    err = capsys.readouterr().err
    assert "no such store folder" in err and len(err.strip().splitlines()) == 1
    lock = StoreLock(tmp_path, "a test holding it")
    lock.acquire()
    try:
        with pytest.raises(ProcessingBusy, match=r"a test holding it \(pid \d+\) is processing this store"):
            StoreLock(tmp_path, "another").acquire()
        assert cli_main(["process", "--store", str(tmp_path), "--watch", "--workers", "0"]) == 1
        assert "a test holding it" in capsys.readouterr().err
    finally:
        lock.release()
