"""The uploader's client (uploader/client.py) against the real ingest server on loopback (uvicorn),
directly or through a TCP proxy that reads the requests back: what is sent, in which order, once;
trash, local copies, a wrong token, a full server disk, pauses, HTTPS with the lab's own CA.
Fixtures `server` and `proxy` are in tests/upload_fixtures.py."""
from __future__ import annotations

import base64
import os
import shutil
import subprocess
import threading
import time

import pytest

from recorder.store import EpisodeStore
from tests.upload_helpers import SESSION, TOKEN, LiveServer, run, sha_of, stored_files, wait_for
from tests.upload_helpers import recorded_episode as make_episode
from tests.upload_helpers import upload_config as config
from uploader import local
from uploader.client import Uploader, UploaderBusy
from uploader.queue import UploadQueue

pytest.importorskip("uvicorn", reason="the ingest server needs the server extra: pip install -e '.[server]'")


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
    assert b"HEAD /files/" not in proxy.seen  # an upload created just now holds nothing: no HEAD before its PATCH
    assert b"GET /episodes/" not in proxy.seen  # the last PATCH's answer said stored, with the sha256
    chunks = sum(-(-(root / SESSION / f"{eid}.mcap").stat().st_size // 2**20) for eid in ids)  # chunk_mib: 1
    assert bytes(proxy.seen).count(b"PATCH /files/") == chunks  # the MCAPs' only: each manifest went with its POST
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


def test_a_recording_that_starts_mid_chunk_pauses_the_upload_there(tmp_path, server):
    """A large chunk does not run on under a new recording: it ends within a second, the server keeps
    the bytes it received (no chunk checksum), and after the recording the upload goes on from there."""
    root = tmp_path / "data"
    eid = make_episode(root, 1, 2_000_000)  # one chunk, 4 s at 0.5 MB/s
    recording = threading.Event()
    up = Uploader(root, config(tmp_path, server.url, chunk_mib=16, bandwidth_limit_mbps=4), recording.is_set)
    up.start()
    try:
        assert wait_for(lambda: up._client is not None and up._client.bytes_sent > 400_000, 10)
        # The bar moves within the chunk (bytes sent), though the server confirms only at its end.
        assert wait_for(lambda: up.state().bytes_done > 300_000, 2), up.state()
        assert up.queue.get(eid).bytes_confirmed < 300_000
        recording.set()
        time.sleep(2.0)  # past the once-a-second check
        sent = up._client.bytes_sent
        time.sleep(0.5)
        assert up._client.bytes_sent == sent < 2_000_000, "the chunk went on under the recording"
        assert up.state().paused == "recording"
        recording.clear()
        assert wait_for(lambda: up.state().done == 1, 20), up.state()
        assert up._client.bytes_sent < 2_000_000 + 2 * 2**18  # resumed where the server was, not from 0
    finally:
        up.stop()
    assert stored_files(server.store) == {eid: sha_of(root, eid)}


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
