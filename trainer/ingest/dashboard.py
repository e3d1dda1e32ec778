"""The data manager's dashboard: `GET /` on the ingest server, one server-rendered HTML page, and
`GET /report/<file>`, the processing report that `dexwild process` writes into the store.

Figures come from the ingest database (episode states, the job table), the raw store's manifests
(durations) and, where processing has run, its per-episode records
(`<store>/work/<config fingerprint>/<episode_id>.json`: kept/rejected, reasons, tracked share).
Every one of these sources is optional and every job kind or state is shown as it is written, so a
newer processing side (new kinds, new states) never breaks the page.

Access: HTTP Basic with a *viewer* token from the server config (`viewers:`), never a device token;
with no viewer configured the dashboard is off (403). Loopback alone is not trusted: behind the
recommended TLS reverse proxy every request comes from 127.0.0.1. Labels (collector, location, task)
and reasons are text from devices and files: every value is escaped, and the page is served with a
Content-Security-Policy that allows no script at all.
"""
from __future__ import annotations

import base64
import contextlib
import hashlib
import hmac
import json
import os
import threading
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from fastapi import Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response

from contract.manifest import ManifestError, manifest_path, read_manifest
from contract.names import UnsafeName, check_name, inside
from trainer.ingest.config import ViewerEntry
from trainer.ingest.dashboard_page import DashboardData, EpisodeLine, ErrorLine, Group, render
from trainer.ingest.jobs import IngestDB
from trainer.process.cache_marks import NOT_FRESH, WORK
from trainer.ingest.uploads import UploadTable

# Where `dexwild process` writes (trainer/process/runner.py WORK, REPORT; report.py PAGE); not imported
# from there, since that pulls the whole pipeline into the server; tests/test_dashboard.py checks they agree.
REPORT_DIR, REPORT_PAGE = "report", "report.html"
REPORT_URL = f"/{REPORT_DIR}/{REPORT_PAGE}"
MAX_ERRORS = 20
# No script may run on these pages: an escaping mistake then cannot become code.
SECURITY_HEADERS = {"Content-Security-Policy": "default-src 'none'; img-src 'self'; style-src 'unsafe-inline'",
                    "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer",
                    "X-Frame-Options": "DENY", "Cache-Control": "no-store"}
# What the report folder may serve (no SVG: it can carry script).
REPORT_TYPES = {".html": "text/html; charset=utf-8", ".png": "image/png", ".jpg": "image/jpeg",
                ".jpeg": "image/jpeg", ".md": "text/plain; charset=utf-8", ".json": "application/json"}
REALM = 'Basic realm="dexwild dashboard", charset="UTF-8"'


# ---- who may look --------------------------------------------------------------------------------

class ViewerCheck:
    """Which viewer an Authorization header belongs to, or None: `Basic base64(name:token)` (what a
    browser sends after its login prompt) or `Bearer <token>` (scripts). Only sha256 digests are
    held; every entry is compared with hmac.compare_digest, none skipped."""

    def __init__(self, entries: list[ViewerEntry]) -> None:
        self._entries = [(e.name, e.sha256.encode("ascii")) for e in entries]

    @property
    def configured(self) -> bool:
        return bool(self._entries)

    def viewer_for(self, authorization: str | None) -> str | None:
        scheme, _, credentials = (authorization or "").strip().partition(" ")
        credentials = credentials.strip()
        if scheme.lower() == "bearer":
            user, token = None, credentials
        elif scheme.lower() == "basic":
            try:
                user, _, token = base64.b64decode(credentials, validate=True).decode("utf-8").partition(":")
            except ValueError:  # not base64 (binascii.Error), not ASCII, not UTF-8
                return None
        else:
            return None
        if not token:
            return None
        presented = hashlib.sha256(token.encode("utf-8")).hexdigest().encode("ascii")
        found = None
        for name, digest in self._entries:
            same_name = user is None or hmac.compare_digest(user.encode(), name.encode())
            if hmac.compare_digest(presented, digest) & same_name:
                found = name
        return found


def refusal(status: int, message: str, headers: dict[str, str] | None = None) -> Response:
    return Response(message + "\n", status_code=status, media_type="text/plain; charset=utf-8",
                    headers={**SECURITY_HEADERS, **(headers or {})})


class _Parsed:
    """Files parsed once and again only when they change (size or mtime), so a page over thousands
    of episodes does not re-read thousands of JSON files on every refresh. `sweep()` forgets the
    files not asked for since the last sweep (episodes deleted, old fingerprints)."""

    def __init__(self) -> None:
        self._cache: dict[Path, tuple[tuple[int, int], Any]] = {}
        self._used: set[Path] = set()

    def get(self, path: Path, parse: Callable[[Path], Any], st: os.stat_result | None = None) -> Any:
        st = st or path.stat()
        stamp = (st.st_mtime_ns, st.st_size)
        hit = self._cache.get(path)
        if hit is None or hit[0] != stamp:
            hit = (stamp, parse(path))
            self._cache[path] = hit
        self._used.add(path)
        return hit[1]

    def sweep(self) -> None:
        self._cache = {p: v for p, v in self._cache.items() if p in self._used}
        self._used = set()


def _record(path: Path) -> dict[str, Any] | None:
    try:
        r = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return r if isinstance(r, dict) else None


class Dashboard:
    """The dashboard of one store: gathers the figures, renders the page, serves the report."""

    def __init__(self, store_root: Path, db: IngestDB, uploads: UploadTable | None, viewers: ViewerCheck,
                 in_thread: Callable[..., Awaitable[Any]]) -> None:
        self.root = Path(store_root)
        self.db = db
        self.uploads = uploads
        self.viewers = viewers
        self._in_thread = in_thread
        self._manifests = _Parsed()
        self._records = _Parsed()
        self._gathering = threading.Lock()  # one page's reading at a time: a refresh storm queues up

    # -- gathering ---------------------------------------------------------------------------------

    def _processing_record(self, work: list[tuple[Path, dict[str, os.stat_result]]], episode_id: str,
                           sha256: str) -> dict[str, Any] | None:
        """The newest processing record of this very file (any config fingerprint), or None."""
        best: tuple[int, dict[str, Any]] | None = None
        for folder, listing in work:
            st = listing.get(f"{episode_id}.json")
            if st is None:
                continue
            r = self._records.get(folder / f"{episode_id}.json", _record, st)
            # Or a mark of the runner's: the file could not be processed (damaged, crashed); the record says why.
            if r is not None and (r.get("sha256") == sha256 or r.get("sha256") in NOT_FRESH) and (
                    best is None or st.st_mtime_ns > best[0]):
                best = (st.st_mtime_ns, r)
        return best[1] if best else None

    def _work_listings(self) -> list[tuple[Path, dict[str, os.stat_result]]]:
        """Each fingerprint folder of the episode cache with its records' stats: one listing per
        folder instead of a lookup per episode."""
        out = []
        with contextlib.suppress(OSError):
            for d in sorted(os.scandir(self.root / WORK), key=lambda d: d.name):
                if d.is_dir():
                    with contextlib.suppress(OSError):
                        out.append((Path(d.path), {e.name: e.stat() for e in os.scandir(d.path) if e.name.endswith(".json")}))
        return out

    def gather(self) -> DashboardData:
        with self._gathering:
            data = self._gather()
            self._manifests.sweep()
            self._records.sweep()
        return data

    def _gather(self) -> DashboardData:
        now = time.time()
        work = self._work_listings()
        latest = self.db.latest_jobs()
        errors: list[ErrorLine] = []
        lines: list[EpisodeLine] = []
        for rec in self.db.episodes("stored"):
            e = EpisodeLine(rec.episode_id, rec.collector, rec.location, rec.task, rec.device, rec.bytes, rec.updated_unix)
            try:
                m = self._manifests.get(manifest_path(self.root / rec.path), read_manifest)
                e.duration_s = float(m.duration_s)
            except (OSError, ManifestError, UnsafeName, ValueError) as exc:
                errors.append(ErrorLine(rec.updated_unix, "manifest unreadable", rec.episode_id, str(exc)))
            if (j := latest.get(rec.episode_id)) is not None:
                e.job = f"{j.kind} {j.state}" + (f" (attempt {j.attempts})" if j.attempts > 1 else "")
            r = self._processing_record(work, rec.episode_id, rec.sha256)
            if r is not None:
                stats = r.get("stats") if isinstance(r.get("stats"), dict) else {}
                share = stats.get("tracked_share") if isinstance(stats.get("tracked_share"), dict) else {}
                e.result = str(r.get("status", "?"))
                e.reasons = [str(x) for x in r.get("reasons", [])] if isinstance(r.get("reasons"), list) else []
                e.tracked_share = {str(k): float(v) for k, v in share.items() if isinstance(v, (int, float))}
            lines.append(e)
        lines.sort(key=lambda e: (-e.received_unix, e.episode_id))
        total = Group("all")
        by: dict[str, dict[str, Group]] = {k: {} for k in ("collector", "location", "task", "day")}
        for e in lines:
            total.add(e)
            for k, label in (("collector", e.collector), ("location", e.location), ("task", e.task),
                             ("day", time.strftime("%Y-%m-%d", time.gmtime(e.received_unix)))):
                by[k].setdefault(label, Group(label)).add(e)
        groups = {k: sorted(v.values(), key=lambda g: (-g.episodes, g.label)) for k, v in by.items()}
        groups["day"].sort(key=lambda g: g.label, reverse=True)  # newest day first
        counts = self.db.episode_counts()
        states = Counter({s: counts.get(s, 0) for s in ("stored", "rejected", "deleted")})
        for rec in self.db.recent_episodes("rejected", MAX_ERRORS):
            errors.append(ErrorLine(rec.updated_unix, "upload rejected", rec.episode_id, rec.reason))
        for j in self.db.job_errors(MAX_ERRORS):
            errors.append(ErrorLine(j.updated_unix, f"{j.kind} job {j.state}", j.episode_id, j.error or "(no error text)"))
        errors.sort(key=lambda x: -x.unix)
        # Lazy: the pipeline's modules are heavy, and only this part of the page needs one.
        from trainer.process.report_data import reason_category

        reasons = Counter(reason_category(r) for e in lines if e.result == "rejected" for r in e.reasons)
        report = self.root / REPORT_DIR / REPORT_PAGE
        return DashboardData(now, lines, total, groups, states, Counter(self.db.job_counts()),
                             errors[:MAX_ERRORS], self._uploads(), reasons.most_common(),
                             report.stat().st_mtime if report.is_file() else None)

    def _uploads(self) -> list[dict[str, Any]]:
        if self.uploads is None:
            return []
        out = [{"episode_id": u.info.episode_id, "role": u.info.role, "device": u.info.device,
                "offset": u.durable_offset, "length": u.info.length, "labels": dict(u.info.labels),
                "last_write_unix": u.last_write_unix()} for u in self.uploads.all()]
        return sorted(out, key=lambda u: -u["last_write_unix"])

    # -- routes ------------------------------------------------------------------------------------

    def _viewer(self, request: Request) -> str | Response:
        if not self.viewers.configured:
            return refusal(403, "the dashboard is off on this server: add a viewer under `viewers:` in its config "
                                "(docs/UPLOAD.md, Dashboard)")
        name = self.viewers.viewer_for(request.headers.get("authorization"))
        if name is None:
            return refusal(401, "a viewer's name and token are needed (HTTP Basic); device tokens do not open "
                                "the dashboard", {"WWW-Authenticate": REALM})
        return name

    async def home(self, request: Request) -> Response:
        who = self._viewer(request)
        if isinstance(who, Response):
            return who
        page = await self._in_thread(lambda: render(self.gather(), who, REPORT_URL))
        return HTMLResponse(page, headers=SECURITY_HEADERS)

    async def report_index(self, request: Request) -> Response:
        return RedirectResponse(REPORT_URL, status_code=307)

    async def report(self, request: Request, name: str) -> Response:
        who = self._viewer(request)
        if isinstance(who, Response):
            return who
        path = self.report_file(name)
        if path is None:
            return refusal(404, "no such file in the processing report")
        return FileResponse(path, media_type=REPORT_TYPES[path.suffix.lower()], headers=SECURITY_HEADERS)

    def report_file(self, name: str) -> Path | None:
        """`<store>/report/<name>` if it is a servable file there: every part a safe name (no '..', no
        hidden files), a known type, and its real path (links resolved) inside the report folder."""
        try:
            parts = [check_name(p, "report file") for p in name.split("/")]
            path = inside(self.root / REPORT_DIR, *parts)
        except UnsafeName:
            return None
        if path.suffix.lower() not in REPORT_TYPES or not path.is_file():
            return None
        return path
