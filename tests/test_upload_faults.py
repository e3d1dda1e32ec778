"""The uploader's client (uploader/client.py) when the connection or a process fails: dropped, stalled
or damaged through a real TCP proxy, the client SIGKILLed mid-upload, the server restarted mid-upload.
Real ingest server on loopback (uvicorn), real MCAP episodes. Fixtures `server` and `proxy` are in
tests/upload_fixtures.py."""
from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest

from app.recorder_upload import upload_view
from tests.conftest import REPO
from tests.upload_helpers import SESSION, LiveServer, MiB, Proxy, run, sha_of, stored_files, wait_for
from tests.upload_helpers import recorded_episode as make_episode
from tests.upload_helpers import upload_config as config
from uploader.client import Uploader
from uploader.queue import UploadQueue

pytest.importorskip("uvicorn", reason="the ingest server needs the server extra: pip install -e '.[server]'")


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
    """With chunk checksums (chunk_checksum: true): the damaged chunk comes back 460 and only it goes again."""
    root = tmp_path / "data"
    eid = make_episode(root, 1, 2_500_000)
    proxy.arm("flip", int(1.3 * MiB))
    run(Uploader(root, config(tmp_path, proxy.url, chunk_checksum=True)))
    assert proxy.fired.is_set() and proxy.checksum_refusals == 1  # the chunk came back 460, was sent again
    assert stored_files(server.store) == {eid: sha_of(root, eid)}


@pytest.mark.parametrize("how", ["server without checksums", "client default"])
def test_byte_flipped_without_checksums_is_rejected_then_sent_again_whole(tmp_path, server, proxy, how):
    """Without chunk checksums (our default; or against tusd, which lacks the extension): the episode's
    sha256 finds it at completion, the episode is refused and goes again."""
    root = tmp_path / "data"
    eid = make_episode(root, 1, 2_500_000)
    proxy.hide_checksum = how == "server without checksums"
    proxy.arm("flip", int(1.3 * MiB))
    up = Uploader(root, config(tmp_path, proxy.url, chunk_checksum=how == "server without checksums"))
    run(up)
    assert proxy.fired.is_set() and b"Upload-Checksum" not in proxy.seen, (up.state(), proxy.sent)
    assert stored_files(server.store) == {eid: sha_of(root, eid)}
    row = UploadQueue(root).get(eid)
    assert row.state == "verified" and row.rejections == 1
    assert [role for _, role in proxy.created()] == ["manifest", "mcap", "manifest", "mcap"]


def test_against_a_plain_tus_server_episodes_stay_unconfirmed_and_once_ends(tmp_path, server, proxy):
    """tusd has no GET /episodes: everything is sent, nothing counts as uploaded (no local copy is
    ever removed for it), and `dexwild upload --once` ends saying so instead of waiting for ever."""
    root = tmp_path / "data"
    eid = make_episode(root, 1, 300_000)
    proxy.plain_tus = True
    rig = tmp_path / "rig.yaml"
    config(tmp_path, proxy.url)  # the token file
    base = (REPO / "configs" / "sim-single.yaml").read_text().replace("data_root: ../data/sim-single", f"data_root: {root}")
    rig.write_text(base + f"upload:\n  server_url: {proxy.url}\n  token_file: token\n  poll_interval_s: 0.05\n"
                          "  backoff_base_s: 0.05\n  backoff_max_s: 0.3\n  min_free_gib: 0\n  pause_while_recording: false\n")
    r = subprocess.run([sys.executable, "-m", "app.upload", "--config", str(rig), "--once", "--no-progress"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stderr
    assert f"{eid}: sent; this server cannot confirm episodes" in r.stderr, r.stderr
    assert stored_files(server.store) == {eid: sha_of(root, eid)}  # it did arrive
    row = UploadQueue(root).get(eid)
    assert row.state == "verifying" and (root / SESSION / f"{eid}.mcap").exists()
    up = Uploader(root, config(tmp_path, proxy.url))  # as the recorder runs it beside the window
    run(up)
    view = upload_view(up.state())  # what the window shows: not a bar stuck at 100%
    assert (view.phase, view.uploading, view.unconfirmed) == ("unconfirmed", 1, 1), view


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
