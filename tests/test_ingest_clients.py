"""The ingest server (trainer/ingest) with other clients than our minimal one: two independent tus
clients (tuspy from PyPI, tus-js-client under node), and three clients uploading at once."""
from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import threading
from pathlib import Path

import pytest

from tests.upload_helpers import TOKEN, Episode, raw_files, state, upload_episode
from tests.upload_helpers import episode_files as make_episode

pytest.importorskip("uvicorn", reason="the ingest server needs the server extra: pip install -e '.[server]'")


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
      uploadDataDuringCreation: job.during_creation,
      onError: reject, onSuccess: () => resolve(u.url)});
    u.start();
  });
}
(async () => { for (const job of JSON.parse(jobs)) console.log('uploaded', await up(job)); })()
  .catch((e) => { console.error(String(e)); process.exit(1); });
"""


@pytest.mark.parametrize("during_creation", [False, True], ids=["patch-only", "creation-with-upload"])
def test_tus_js_client_uploads_an_episode_that_is_stored_intact(server, tmp_path, tus_js, during_creation):
    ep = make_episode(tmp_path / "rec", "rig1-20260101T000000Z-012", size=500_000)
    script = tus_js / "upload.js"
    script.write_text(JS_UPLOAD, encoding="utf-8")
    jobs = [{"path": str(f), "metadata": labels(ep, role), "during_creation": during_creation}
            for role, f in (("manifest", ep.json), ("mcap", ep.mcap))]
    r = subprocess.run(["node", str(script), f"http://127.0.0.1:{server.port}/files/", TOKEN, json.dumps(jobs)],
                       cwd=tus_js, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("uploaded http://127.0.0.1") == 2
    assert state(server.port, ep.episode_id)["state"] == "stored"
    assert raw_files(tmp_path / "store")[0].read_bytes() == ep.mcap.read_bytes()


# ---- many clients at once -----------------------------------------------------------------------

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
