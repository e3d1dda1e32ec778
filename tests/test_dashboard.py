"""The data manager's dashboard (trainer/ingest/dashboard.py): a real ingest server on loopback holding
episodes uploaded through it and processed by the real pipeline, seen in a real headless Chromium
(Debian's `chromium`, driven over the DevTools protocol on its pipe). Set DEXWILD_UPDATE_DOCS=1 to keep
the screenshot as docs/dashboard.png."""
from __future__ import annotations

import base64
import json
import os
import queue
import shutil
import sqlite3
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.config import load_rig_config
from app.wiring import simulate_rig
from contract.manifest import manifest_path, read_manifest
from tests.conftest import CONFIGS, REPO
from tests.upload_helpers import (TOKEN, Episode, LiveServer, call, config_for, create, episode_files, patch, send,
                                  upload_episode)
from trainer.ingest import dashboard
from trainer.ingest.config import ViewerEntry, load_server_config
from trainer.ingest.jobs import IngestDB
from trainer.ingest.tokens import token_hash
from trainer.process.config import ProcessConfig
from trainer.process.runner import process_store
from yamlconfig import ConfigError

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed and could not be "
                                    "(tools/system-deps.sh installs it: apt-get install chromium)")
VIEWER, VIEWER_TOKEN = "maria", "dw_viewer-token-for-the-dashboard-tests"
HOSTILE = '<b id="pwn">Eve</b> & <script>document.title="pwned"</script>'
MiB = 2**20


def basic(name: str, token: str) -> dict[str, str]:
    return {"Authorization": "Basic " + base64.b64encode(f"{name}:{token}".encode()).decode()}


def get(port: int, path: str, headers: dict | None = None) -> tuple[int, dict, bytes]:
    """A GET without the device token (the dashboard's own credentials, if any, in `headers`)."""
    return call(port, "GET", path, headers=headers, token=None)


# ---- a headless Chromium over the DevTools protocol ----------------------------------------------

# Puts the pipe ends on the fds 3 and 4 that `--remote-debugging-pipe` reads and writes, then becomes
# chromium: no preexec_fn in a process full of server threads.
_TRAMPOLINE = "import os,sys; os.dup2(int(sys.argv[1]), 3); os.dup2(int(sys.argv[2]), 4); os.execv(sys.argv[3], sys.argv[3:])"


class Tab:
    """One page in its own browser context (its own HTTP auth cache), answering auth challenges
    with `credentials` (None: cancel, as a person closing the login prompt)."""

    def __init__(self, browser: Browser, credentials: tuple[str, str] | None) -> None:
        self.browser, self.credentials = browser, credentials
        self.documents: list[tuple[str, int]] = []  # (url, HTTP status) of every page loaded
        self.challenges: list[dict] = []
        self.loads = 0
        ctx = browser.call("Target.createBrowserContext")["browserContextId"]
        target = browser.call("Target.createTarget", {"url": "about:blank", "browserContextId": ctx})["targetId"]
        self.session = browser.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        browser.tabs[self.session] = self
        for method, params in (("Page.enable", {}), ("Network.enable", {}), ("Runtime.enable", {}),
                               ("Fetch.enable", {"handleAuthRequests": True, "patterns": [{"urlPattern": "*"}]})):
            self.call(method, params)

    def call(self, method: str, params: dict | None = None) -> dict:
        return self.browser.call(method, params, self.session)

    def event(self, method: str, p: dict) -> None:
        if method == "Fetch.requestPaused":
            self.browser.send("Fetch.continueRequest", {"requestId": p["requestId"]}, self.session)
        elif method == "Fetch.authRequired":
            self.challenges.append(p["authChallenge"])
            answer = ({"response": "ProvideCredentials", "username": self.credentials[0], "password": self.credentials[1]}
                      if self.credentials else {"response": "CancelAuth"})
            self.browser.send("Fetch.continueWithAuth", {"requestId": p["requestId"], "authChallengeResponse": answer},
                              self.session)
        elif method == "Network.responseReceived" and p.get("type") == "Document":
            self.documents.append((p["response"]["url"], p["response"]["status"]))
        elif method == "Page.loadEventFired":
            self.loads += 1

    def navigate(self, url: str) -> None:
        before = self.loads
        result = self.call("Page.navigate", {"url": url})
        assert not result.get("errorText"), f"{url}: {result['errorText']}"
        self.wait_loaded(before)

    def wait_loaded(self, before: int) -> None:
        self.browser.pump(lambda: self.loads > before, "the page's load event")

    def js(self, expression: str):
        r = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True})
        assert "exceptionDetails" not in r, r["exceptionDetails"]
        return r["result"].get("value")

    def screenshot(self, path: Path, width: int = 1280) -> None:
        self.call("Emulation.setDeviceMetricsOverride", {"width": width, "height": 800, "deviceScaleFactor": 1, "mobile": False})
        height = min(int(self.js("document.documentElement.scrollHeight")), 4000)
        self.call("Emulation.setDeviceMetricsOverride", {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})
        path.write_bytes(base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"})["data"]))


class Browser:
    """Chromium with `--remote-debugging-pipe`: DevTools messages are JSON, each ended by a NUL byte."""

    def __init__(self, profile: Path) -> None:
        to_r, to_w = os.pipe()
        from_r, from_w = os.pipe()
        args = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
                "--no-default-browser-check", "--disable-extensions", "--hide-scrollbars", "--remote-debugging-pipe",
                f"--user-data-dir={profile}", "about:blank"]
        self.proc = subprocess.Popen([sys.executable, "-c", _TRAMPOLINE, str(to_r), str(from_w), *args],
                                     pass_fds=(to_r, from_w), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_r)
        os.close(from_w)
        self._out = os.fdopen(to_w, "wb", buffering=0)
        self._in = os.fdopen(from_r, "rb", buffering=0)
        self._messages: queue.Queue = queue.Queue()
        self._next_id = 0
        self.tabs: dict[str, Tab] = {}
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        pending = b""
        while chunk := self._in.read(1 << 16):
            pending += chunk
            *whole, pending = pending.split(b"\0")
            for m in whole:
                self._messages.put(json.loads(m))
        self._messages.put(None)  # the browser went away

    def send(self, method: str, params: dict | None = None, session: str | None = None) -> int:
        self._next_id += 1
        msg = {"id": self._next_id, "method": method, "params": params or {}} | ({"sessionId": session} if session else {})
        self._out.write(json.dumps(msg).encode() + b"\0")
        return self._next_id

    def _dispatch(self, timeout: float) -> dict | None:
        msg = self._messages.get(timeout=timeout)
        assert msg is not None, f"chromium ended (exit status {self.proc.poll()})"
        if "method" in msg and msg.get("sessionId") in self.tabs:
            self.tabs[msg["sessionId"]].event(msg["method"], msg.get("params", {}))
        return msg

    def call(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 60.0) -> dict:
        want = self.send(method, params, session)
        deadline = time.monotonic() + timeout
        while True:
            msg = self._dispatch(max(0.01, deadline - time.monotonic()))
            if msg.get("id") == want:
                assert "error" not in msg, f"{method}: {msg['error']}"
                return msg["result"]

    def pump(self, done, what: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while not done():
            assert time.monotonic() < deadline, f"chromium: gave up waiting for {what}"
            try:
                self._dispatch(0.1)
            except queue.Empty:
                pass

    def close(self) -> None:
        try:
            self.send("Browser.close")
            self.proc.wait(15)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()
            self.proc.wait(5)


# ---- a store with a few episodes, uploaded and processed ------------------------------------------

def simulated(root: Path, rig_id: str, episodes: int, collector: str, location: str, task: str, **sim) -> list[Episode]:
    rig = load_rig_config(CONFIGS / "sim-single.yaml", root)
    rig.rig.id = rig_id  # episode ids differ even when two runs start in the same second
    rig.session.collectors, rig.session.locations, rig.session.tasks = [collector], [location], [task]
    for k, v in sim.items():
        setattr(rig.simulation, k, v)
    out = []
    for m in simulate_rig(rig, episodes, 3.0):
        mcap, = root.rglob(m.file)
        out.append(Episode(m.episode_id, mcap, manifest_path(mcap)))
    return out


@dataclass
class Site:
    server: LiveServer
    store: Path
    stored: list[Episode]
    corrupt: Episode
    deleted: Episode
    partial: Episode
    failed: Episode  # its processing job failed
    outcomes: dict  # episode id -> the processing record
    tmp: Path

    @property
    def port(self) -> int:
        return self.server.port


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dashboard")
    good = simulated(tmp / "rec-a", "sim-a", 2, HOSTILE, "Cafeteria", "spray_bottle")
    occluded = simulated(tmp / "rec-b", "sim-b", 1, "bob", "Lab", "toy_cleanup", occlusion_share=0.7, seed=5)
    junk = episode_files(tmp / "rec-c" / "s", "rig1-20260101T000000Z-001")  # ana, Main Cafeteria, pour; not images
    corrupt = episode_files(tmp / "rec-c" / "s", "rig1-20260101T000000Z-002", seed=1)
    deleted = episode_files(tmp / "rec-c" / "s", "rig1-20260101T000000Z-003", seed=2)
    partial = episode_files(tmp / "rec-c" / "s", "rig1-20260101T000000Z-004", seed=3)
    store = tmp / "store"
    config = config_for(store, viewers=[ViewerEntry(VIEWER, token_hash(VIEWER_TOKEN))])
    with LiveServer(config) as server:
        for ep in good + occluded + [junk, deleted]:
            assert upload_episode(server.port, ep, chunk=4 * MiB)["dexwild-episode-state"] == "stored"
        send(server.port, corrupt, "manifest")
        flipped = bytearray(corrupt.mcap.read_bytes())
        flipped[5000] ^= 0xFF  # a byte flipped in transit: the episode is rejected
        assert send(server.port, corrupt, "mcap", bytes(flipped))["dexwild-episode-state"] == "rejected"
        assert call(server.port, "DELETE", f"/episodes/{deleted.episode_id}")[0] == 204
        status, h, _ = create(server.port, partial, "mcap", meta={"collector": HOSTILE})
        assert status == 201
        assert patch(server.port, h["location"], 0, partial.mcap.read_bytes()[:50_000])[0] == 204
        summary = process_store(store, ProcessConfig(), workers=0, progress=False)
        # What the processing side does with the job table: every job done but one, which failed; and a
        # job of a kind and state this page does not know (a newer processing side may write them).
        db = IngestDB(store)
        while (job := db.claim()) is not None:
            db.finish(job.job_id, f"tracker crashed: {HOSTILE}" if job.episode_id == junk.episode_id else "")
        db.close()
        with sqlite3.connect(store / "ingest.sqlite") as con:
            now = time.time()
            con.execute("INSERT INTO jobs (episode_id, kind, state, created_unix, updated_unix) VALUES (?,?,?,?,?)",
                        (good[0].episode_id, "reprocess", "paused", now, now))
        (store / "work" / "0000broken").mkdir()
        (store / "work" / "0000broken" / f"{good[1].episode_id}.json").write_text("{not json")
        yield Site(server, store, good + occluded + [junk], corrupt, deleted, partial, junk, summary.outcomes, tmp)


@pytest.fixture(scope="module")
def browser(site):
    b = Browser(site.tmp / "profile")
    yield b
    b.close()


@pytest.fixture(scope="module")
def page(site, browser):
    """The dashboard as the viewer sees it, after the browser's login prompt."""
    tab = Tab(browser, (VIEWER, VIEWER_TOKEN))
    tab.navigate(f"{site.server.url}/")
    return tab


TABLE_JS = "[...document.querySelectorAll('#%s tr')].slice(1).map(r => [...r.cells].map(c => c.textContent))"


# ---- what the data manager sees --------------------------------------------------------------------

@needs_chromium
def test_the_page_comes_after_a_basic_login_and_counts_what_was_uploaded(site, page):
    assert page.documents[-1] == (f"{site.server.url}/", 200)
    assert page.challenges and page.challenges[0]["scheme"].lower() == "basic"
    per_collector = {r[0]: int(r[1]) for r in page.js(TABLE_JS % "by-collector")}
    assert per_collector == {HOSTILE: 2, "bob": 1, "ana": 1}
    assert {r[0]: int(r[1]) for r in page.js(TABLE_JS % "by-location")} == {"Cafeteria": 2, "Lab": 1, "Main Cafeteria": 1}
    assert {r[0]: int(r[1]) for r in page.js(TABLE_JS % "by-task")} == {"spray_bottle": 2, "toy_cleanup": 1, "pour": 1}
    db = IngestDB(site.store)
    days = {time.strftime("%Y-%m-%d", time.gmtime(r.updated_unix)) for r in db.episodes("stored")}
    db.close()
    assert {r[0]: int(r[1]) for r in page.js(TABLE_JS % "by-day")} == {d: 4 for d in days}
    totals = {r[0]: r[1] for r in page.js("[...document.querySelectorAll('#totals tr')].map(r => [r.id, r.cells[1].textContent])")}
    seconds = round(sum(read_manifest(e.json).duration_s for e in site.stored))
    assert totals["total-duration"] == f"0:00:{seconds:02d}"
    kept = sum(1 for r in site.outcomes.values() if r["status"] == "kept")
    assert (totals["total-episodes"], totals["total-kept"], totals["total-rejected"]) == ("4", str(kept), str(4 - kept))
    assert (totals["total-upload-rejected"], totals["total-deleted"], totals["total-receiving"]) == ("1", "1", "1")
    assert "failed 1" in totals["total-jobs"] and "paused 1" in totals["total-jobs"]  # a state it does not know


@needs_chromium
def test_hostile_labels_and_errors_are_shown_as_text_never_as_markup(page):
    assert page.js("document.querySelector('#pwn')") is None
    assert page.js("document.scripts.length") == 0
    assert page.js("document.title") == "DexWild ingest dashboard"
    cells = page.js("[...document.querySelectorAll('td')].map(c => c.textContent)")
    assert cells.count(HOSTILE) >= 3  # the two episodes' rows and the per-collector row
    errors = page.js(TABLE_JS % "errors")
    assert any(HOSTILE in r[3] for r in errors)  # the failed job's error
    uploads = page.js(TABLE_JS % "uploads")
    assert len(uploads) == 1 and uploads[0][4].startswith(HOSTILE)


@needs_chromium
def test_each_episode_shows_its_processing_result_reasons_and_tracked_share(site, page):
    rows = {r[1]: r for r in page.js(TABLE_JS % "episodes")}
    assert set(rows) == {e.episode_id for e in site.stored}
    classes = page.js("Object.fromEntries([...document.querySelectorAll('#episodes tr')].slice(1)"
                      ".map(r => [r.cells[1].textContent, r.className]))")
    for eid, record in site.outcomes.items():
        row = rows[eid]
        assert row[9] == record["status"]
        share = record["stats"].get("tracked_share") or {}
        assert row[10] == (", ".join(f"{s} {v:.0%}" for s, v in share.items()) or "-")
        for reason in record["reasons"]:
            assert reason in row[11]
        assert (classes[eid] == "rejected") == (record["status"] == "rejected")
    assert any(r["status"] == "rejected" and r["reasons"] for r in site.outcomes.values()), "no rejection to show"
    assert rows[site.failed.episode_id][8] == "process failed"


@needs_chromium
def test_the_last_errors_name_the_rejected_upload_and_the_failed_job(site, page):
    errors = page.js(TABLE_JS % "errors")
    by_episode = {r[2]: r for r in errors}
    assert by_episode[site.corrupt.episode_id][1] == "upload rejected"
    assert "corrupted in transit" in by_episode[site.corrupt.episode_id][3]
    assert by_episode[site.failed.episode_id][1] == "process job failed"


@needs_chromium
def test_the_report_link_opens_the_processing_report(site, page):
    href = page.js("document.querySelector('a#report').href")
    assert href == f"{site.server.url}{dashboard.REPORT_URL}"
    before = page.loads
    page.js("document.querySelector('a#report').click()")
    page.wait_loaded(before)
    assert page.documents[-1] == (href, 200)
    assert page.js("document.title") == "Processing report"
    images = page.js("[...document.images].map(i => [i.getAttribute('src'), i.naturalWidth])")
    assert images and all(w > 0 for _, w in images), images  # its figures load through /report/ too
    page.navigate(f"{site.server.url}/")  # back, for the tests after this one


@needs_chromium
def test_screenshot_of_the_dashboard(site, page):
    shot = site.tmp / "dashboard.png"
    page.screenshot(shot)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[1] == 1280 and img.shape[0] > 600
    assert img.std() > 20  # a drawn page, not a blank one
    assert np.mean(np.all(img > 245, axis=2)) < 0.98
    if os.environ.get("DEXWILD_UPDATE_DOCS") == "1":
        shutil.copy(shot, REPO / "docs" / "dashboard.png")


@needs_chromium
def test_without_a_login_the_browser_gets_401_and_no_data(site, browser):
    tab = Tab(browser, None)
    tab.navigate(f"{site.server.url}/")
    assert tab.documents[-1] == (f"{site.server.url}/", 401)
    text = tab.js("document.body.innerText")
    assert "viewer" in text and not any(e.episode_id in text for e in site.stored)


# ---- access, over plain HTTP --------------------------------------------------------------------------

def test_only_a_viewer_token_opens_the_dashboard(site):
    port = site.port
    for headers in (None, {"Authorization": f"Bearer {TOKEN}"}, basic(VIEWER, TOKEN), basic(VIEWER, "wrong"),
                    basic("someone", VIEWER_TOKEN), {"Authorization": "Basic !!notbase64"}, {"Authorization": "Digest x"}):
        status, h, body = get(port, "/", headers)
        assert status == 401, headers
        assert h["www-authenticate"].startswith("Basic ") and site.stored[0].episode_id.encode() not in body
        assert get(port, dashboard.REPORT_URL, headers)[0] == 401
    status, h, body = get(port, "/", basic(VIEWER, VIEWER_TOKEN))
    assert status == 200 and "script-src" not in h["content-security-policy"] and "default-src 'none'" in h["content-security-policy"]
    assert get(port, "/", {"Authorization": f"Bearer {VIEWER_TOKEN}"})[0] == 200  # for scripts
    # The viewer token is no device token: it uploads nothing.
    assert call(port, "GET", "/episodes", token=VIEWER_TOKEN)[0] == 401


def test_the_report_route_stays_inside_the_report_folder(site):
    auth = basic(VIEWER, VIEWER_TOKEN)
    report = site.store / dashboard.REPORT_DIR
    (report / "leak.json").symlink_to(site.store / "ingest.sqlite")
    (report / ".hidden.html").write_text("secret")
    (report / "notes.sqlite").write_text("secret")
    status, h, body = get(site.port, dashboard.REPORT_URL, auth)
    assert status == 200 and b"Processing report" in body and h["content-type"].startswith("text/html")
    img = next(p.name for p in report.glob("*.png"))
    status, h, body = get(site.port, f"/report/{img}", auth)
    assert status == 200 and h["content-type"] == "image/png" and body[:4] == b"\x89PNG"
    for path in ("/report/../ingest.sqlite", "/report/%2e%2e/ingest.sqlite", "/report/..%2Fingest.sqlite",
                 "/report/leak.json", "/report/.hidden.html", "/report/notes.sqlite", "/report/nope.html",
                 "/report//etc/passwd", "/report/%2Fetc%2Fpasswd"):
        status, _, body = get(site.port, path, auth)
        assert status == 404, path
        assert b"SQLite" not in body and b"secret" not in body and b"root:" not in body
    status, h, _ = get(site.port, "/report", auth)
    assert status == 307 and h["location"] == dashboard.REPORT_URL


def test_with_no_viewer_configured_the_dashboard_is_off(tmp_path):
    with LiveServer(config_for(tmp_path / "store")) as server:
        for headers in (None, {"Authorization": f"Bearer {TOKEN}"}):
            status, _, body = get(server.port, "/", headers)
            assert status == 403 and b"viewers:" in body and body.count(b"\n") == 1
        assert get(server.port, dashboard.REPORT_URL)[0] == 403


def test_an_empty_store_renders_and_says_there_is_no_report(tmp_path):
    config = config_for(tmp_path / "store", viewers=[ViewerEntry(VIEWER, token_hash(VIEWER_TOKEN))])
    with LiveServer(config) as server:
        status, _, body = get(server.port, "/", basic(VIEWER, VIEWER_TOKEN))
    assert status == 200 and b"No processing report yet" in body and b'<tr id="total-episodes"><th>episodes stored</th><td class="n">0</td>' in body


# ---- config and constants -----------------------------------------------------------------------------

def test_viewers_in_the_server_config(tmp_path):
    example = load_server_config(CONFIGS / "server.yaml")
    assert [v.name for v in example.viewers] == ["local-test"]
    assert example.viewers[0].sha256 == token_hash("dw_local-test-viewer-not-a-secret")  # documented in the file
    path = tmp_path / "server.yaml"
    for text, where in ((f"viewers:\n  - {{name: a, sha256: \"{'a' * 64}\"}}\n  - {{name: a, sha256: \"{'b' * 64}\"}}\n",
                         "viewers[1].name"),
                        ("viewers:\n  - {name: a, sha256: short}\n", "viewers[0].sha256"),
                        (f"viewers:\n  - {{name: 'a b', sha256: \"{'a' * 64}\"}}\n", "viewers[0].name")):
        path.write_text(text)
        with pytest.raises(ConfigError) as info:
            load_server_config(path)
        assert where in str(info.value) and "\n" not in str(info.value)


def test_the_dashboard_reads_where_the_pipeline_writes():
    from trainer.process import report, runner

    assert (dashboard.REPORT_DIR, dashboard.REPORT_PAGE) == (runner.REPORT, report.PAGE)


@pytest.mark.parametrize("mark", ["crashed", "damaged"])
def test_an_episode_the_pipeline_could_not_process_shows_why(tmp_path, mark):
    from trainer.process import cache_marks, runner
    from trainer.process.episode import REJECTED, EpisodeOutcome

    ep = episode_files(tmp_path / "rec" / "s", "rig1-20260101T000000Z-001")
    with LiveServer(config_for(tmp_path / "store")) as server:
        assert upload_episode(server.port, ep)["dexwild-episode-state"] == "stored"
        why = f"processing {mark}: (ValueError: a test); tried again on the next run"
        work = tmp_path / "store" / cache_marks.WORK / ProcessConfig().episode_fingerprint()
        work.mkdir(parents=True)
        runner._save(work, getattr(cache_marks, mark.upper()), EpisodeOutcome(ep.episode_id, REJECTED, [why]), {})
        [line] = server.ingest.dashboard.gather().episodes
    assert (line.episode_id, line.result, line.reasons) == (ep.episode_id, "rejected", [why])


def test_the_dashboards_aggregates_agree_with_the_rows(tmp_path):
    """What a page view asks of the database in SQL (newest job per episode, counts, the newest
    errors) equals what reading every row would say."""
    from trainer.ingest.jobs import EpisodeRecord

    db = IngestDB(tmp_path)
    try:
        for i in range(30):
            state = ("stored", "rejected", "deleted")[i % 3]
            db.set_episode(EpisodeRecord(f"ep-{i:02d}", state, "a" * 64, 10, f"why {i}" if state == "rejected" else "",
                                         "", "", "c", "l", "t", "dev", 1000.0 + i), job_kind="process")
        for _ in range(3):  # more attempts and jobs, some failing, some retried with their reason
            for job in db.claim_all():
                n = int(job.episode_id[3:])
                if n % 4 == 0:
                    db.finish(job.job_id, f"boom {n}")
                elif n % 4 == 1:
                    db.retry(job.job_id, f"again {n}")
                else:
                    db.finish(job.job_id)
        db.set_episode(EpisodeRecord("ep-05", "stored", "a" * 64, 10, "", "", "", "c", "l", "t", "dev", 2000.0), job_kind="remove")
        jobs = db.jobs()
        newest = {}
        for j in jobs:
            newest[j.episode_id] = j
        assert db.latest_jobs() == newest and db.latest_jobs()["ep-05"].kind == "remove"
        assert db.job_counts() == dict(Counter(j.state for j in jobs))
        assert db.episode_counts() == dict(Counter(r.state for s in ("stored", "rejected", "deleted") for r in db.episodes(s)))
        errors = sorted((j for j in jobs if j.error or j.state == "failed"), key=lambda j: (-j.updated_unix, -j.job_id))[:5]
        assert [j.job_id for j in db.job_errors(5)] == [j.job_id for j in errors] and errors
        assert [r.episode_id for r in db.recent_episodes("rejected", 3)] == ["ep-28", "ep-25", "ep-22"]
    finally:
        db.close()
