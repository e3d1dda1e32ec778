"""The ingest server's tus protocol (trainer/ingest, docs/UPLOAD.md) on a real uvicorn on loopback, driven
by our minimal client (tests/upload_helpers.py): real episode files, real sockets. Fixtures `server`
and `ep` are in tests/upload_fixtures.py."""
from __future__ import annotations

import base64
import hashlib
import json

import pytest

from contract.manifest import manifest_path, read_manifest
from tests.upload_helpers import (LiveServer, assert_nothing_stored, call, config_for, create, metadata, patch, raw_files,
                                  resume, send, settled, state, upload_episode, wait_until)
from tests.upload_helpers import episode_files as make_episode
from trainer.ingest.config import TokenEntry
from trainer.ingest.tokens import token_hash
from trainer.store import RawStore

pytest.importorskip("uvicorn", reason="the ingest server needs the server extra: pip install -e '.[server]'")


def test_options_needs_no_token_and_advertises_the_extensions(server):
    status, h, _ = call(server.port, "OPTIONS", "/files/", token=None, headers={"Tus-Resumable": ""})
    assert status == 204
    assert h["tus-resumable"] == "1.0.0" and h["tus-version"] == "1.0.0"
    assert set(h["tus-extension"].split(",")) == {"creation", "creation-with-upload", "termination", "expiration",
                                                  "checksum"}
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


def test_creation_with_upload_takes_the_first_bytes_with_the_post(server, ep, tmp_path):
    def post(role: str, data: bytes, headers: dict | None = None, length: int | None = None):
        f = ep.json if role == "manifest" else ep.mcap
        h = {"Upload-Length": str(f.stat().st_size if length is None else length), "Upload-Metadata": metadata(ep, role),
             "Content-Type": "application/offset+octet-stream"} | (headers or {})
        return call(server.port, "POST", "/files/", data, h)

    manifest, mcap = ep.json.read_bytes(), ep.mcap.read_bytes()
    status, h, body = post("manifest", manifest)  # the whole file with its creation
    assert status == 201 and h["upload-offset"] == str(len(manifest)) and h["dexwild-episode-state"] == "pending", body
    # Part of a file, with a wrong checksum: the upload exists, nothing of the body counts, and the
    # answer says where to go on.
    wrong = "sha256 " + base64.b64encode(hashlib.sha256(b"other").digest()).decode()
    status, h, _ = post("mcap", mcap[:70_000], {"Upload-Checksum": wrong})
    assert status == 460 and h["upload-offset"] == "0" and h["location"].startswith("/files/")
    status, h, _ = post("mcap", mcap[:70_000])  # a right one this time
    assert status == 201 and h["upload-offset"] == "70000"
    assert resume(server.port, h["location"], mcap)["dexwild-episode-state"] == "stored"
    assert raw_files(tmp_path / "store")[0].read_bytes() == mcap
    # Refused before anything is created: a body past the length, or not declared as upload bytes.
    other = make_episode(tmp_path / "rec2", "rig1-20260101T000000Z-077")
    n_uploads = len(server.ingest.uploads.all())
    status, _, body = call(server.port, "POST", "/files/", b"x" * 10, {
        "Upload-Length": "5", "Upload-Metadata": metadata(other, "manifest"),
        "Content-Type": "application/offset+octet-stream"})
    assert status == 400 and b"would pass Upload-Length 5" in body
    status, _, _ = call(server.port, "POST", "/files/", b"{}", {
        "Upload-Length": "2", "Upload-Metadata": metadata(other, "manifest"), "Content-Type": "application/json"})
    assert status == 415 and len(server.ingest.uploads.all()) == n_uploads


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
