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
import html
import json
import os
import threading
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fastapi import Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response

from contract.manifest import ManifestError, manifest_path, read_manifest
from contract.names import UnsafeName, check_name, inside
from trainer.ingest.config import ViewerEntry
from trainer.ingest.jobs import IngestDB, Job
from trainer.ingest.uploads import UploadTable

# Where `dexwild process` writes (trainer/process/runner.py WORK, REPORT; report.py PAGE); not imported
# from there, since that pulls the whole pipeline into the server; tests/test_dashboard.py checks they agree.
WORK_DIR, REPORT_DIR, REPORT_PAGE = "work", "report", "report.html"
REPORT_URL = f"/{REPORT_DIR}/{REPORT_PAGE}"
MAX_EPISODE_ROWS = 500  # the episode table shows the newest; the totals and groups count every episode
MAX_ERRORS = 20
REFRESH_S = 60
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


# ---- the figures ---------------------------------------------------------------------------------

@dataclass
class Group:
    """Stored episodes of one collector, location, task or day (or all of them)."""

    label: str
    episodes: int = 0
    seconds: float = 0.0
    bytes: int = 0
    kept: int = 0
    rejected: int = 0  # by processing
    waiting: int = 0  # no processing result yet

    def add(self, e: EpisodeLine) -> None:
        self.episodes += 1
        self.seconds += e.duration_s or 0.0
        self.bytes += e.bytes
        self.kept += e.result == "kept"
        self.rejected += e.result == "rejected"
        self.waiting += not e.result


@dataclass
class EpisodeLine:
    episode_id: str
    collector: str
    location: str
    task: str
    device: str
    bytes: int
    received_unix: float
    duration_s: float | None = None  # None: its manifest could not be read
    job: str = ""  # the latest job, "<kind> <state>"
    result: str = ""  # the processing record's status (kept | rejected | what a newer pipeline writes)
    reasons: list[str] = field(default_factory=list)
    tracked_share: dict[str, float] = field(default_factory=dict)


@dataclass
class ErrorLine:
    unix: float
    what: str
    episode_id: str
    text: str


@dataclass
class DashboardData:
    generated_unix: float
    episodes: list[EpisodeLine]  # stored, newest first
    total: Group
    groups: dict[str, list[Group]]  # "collector" | "location" | "task" | "day" -> groups, most episodes first
    states: Counter  # episode rows by state (stored, rejected, deleted, ...)
    jobs: Counter  # job rows by state
    errors: list[ErrorLine]  # newest first
    uploads: list[dict[str, Any]]  # in progress
    reasons: list[tuple[str, int]]  # processing rejection reasons, counted by kind
    report_unix: float | None  # when the processing report was written; None: there is none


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
            # "damaged": the runner's mark for a stored file whose bytes changed since import.
            if r is not None and r.get("sha256") in (sha256, "damaged") and (best is None or st.st_mtime_ns > best[0]):
                best = (st.st_mtime_ns, r)
        return best[1] if best else None

    def _work_listings(self) -> list[tuple[Path, dict[str, os.stat_result]]]:
        """Each fingerprint folder of the episode cache with its records' stats: one listing per
        folder instead of a lookup per episode."""
        out = []
        with contextlib.suppress(OSError):
            for d in sorted(os.scandir(self.root / WORK_DIR), key=lambda d: d.name):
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
        jobs = self.db.jobs()
        latest: dict[str, Job] = {}
        for j in jobs:
            latest[j.episode_id] = j  # ordered by job_id: the last one is the newest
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
        states = Counter({s: len(self.db.episodes(s)) for s in ("stored", "rejected", "deleted")})
        for rec in self.db.episodes("rejected"):
            errors.append(ErrorLine(rec.updated_unix, "upload rejected", rec.episode_id, rec.reason))
        for j in jobs:
            if j.error or j.state == "failed":
                errors.append(ErrorLine(j.updated_unix, f"{j.kind} job {j.state}", j.episode_id,
                                        j.error or "(no error text)"))
        errors.sort(key=lambda x: -x.unix)
        # Lazy: the pipeline's modules are heavy, and only this part of the page needs one.
        from trainer.process.report_data import reason_category

        reasons = Counter(reason_category(r) for e in lines if e.result == "rejected" for r in e.reasons)
        report = self.root / REPORT_DIR / REPORT_PAGE
        return DashboardData(now, lines, total, groups, states, Counter(j.state for j in jobs),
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
        page = await self._in_thread(lambda: render(self.gather(), who))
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


# ---- the page ------------------------------------------------------------------------------------

_STYLE = """body{font-family:sans-serif;margin:1.2em;color:#222;max-width:1600px}
h1{font-size:1.4em}h2{margin:1.2em 0 .3em;font-size:1.1em}table{border-collapse:collapse;font-size:13px}
td,th{border:1px solid #ccc;padding:2px 7px;text-align:left;vertical-align:top}th{background:#eee}
td.n{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}tr.rejected td,tr.bad td{background:#fdecea}
.note{color:#555;font-size:13px}.grid{display:flex;flex-wrap:wrap;gap:0 2em}"""


class _Raw(str):
    """HTML made here from escaped parts; every other cell value is escaped by _td."""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _td(value: Any, cls: str = "") -> str:
    text = value if isinstance(value, _Raw) else _e(value)
    return f'<td class="{cls}">{text}</td>' if cls else f"<td>{text}</td>"


def _table(tid: str, header: list[str], rows: list[list[str]], classes: list[str] | None = None) -> str:
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join((f'<tr class="{c}">' if c else "<tr>") + "".join(r) + "</tr>"
                   for r, c in zip(rows, classes or [""] * len(rows)))
    return f'<table id="{tid}"><tr>{head}</tr>{body}</table>'


def _size(n: int) -> str:
    for unit, k in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= k:
            return f"{n / k:.1f} {unit}"
    return f"{n} B"


def _hms(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _when(unix: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(unix)) + " UTC"


def _group_table(kind: str, groups: list[Group]) -> str:
    rows = [[_td(g.label or "(none)"), _td(g.episodes, "n"), _td(_hms(g.seconds), "n"), _td(_size(g.bytes), "n"),
             _td(g.kept, "n"), _td(g.rejected, "n"), _td(g.waiting, "n")] for g in groups]
    header = [kind, "episodes", "duration h:mm:ss", "size", "kept", "rejected", "not processed yet"]
    return f"<div><h2>Per {_e(kind)}</h2>" + _table(f"by-{kind}", header, rows) + "</div>"


def _totals(d: DashboardData) -> str:
    t = d.total
    jobs = ", ".join(f"{state} {n}" for state, n in sorted(d.jobs.items())) or "none"
    items = [("episodes", "episodes stored", t.episodes), ("duration", "recorded, h:mm:ss", _hms(t.seconds)),
             ("bytes", "size", _size(t.bytes)), ("kept", "kept by processing", t.kept),
             ("rejected", "rejected by processing", t.rejected), ("waiting", "not processed yet", t.waiting),
             ("upload-rejected", "uploads rejected (client re-sends)", d.states["rejected"]),
             ("deleted", "deleted by their device", d.states["deleted"]),
             ("receiving", "uploads in progress", len(d.uploads)), ("jobs", "processing jobs", jobs)]
    rows = "".join(f'<tr id="total-{k}"><th>{_e(label)}</th>{_td(v, "n")}</tr>' for k, label, v in items)
    return f'<table id="totals">{rows}</table>'


def _episode_rows(d: DashboardData) -> str:
    rows, classes = [], []
    for e in d.episodes[:MAX_EPISODE_ROWS]:
        share = ", ".join(f"{side} {v:.0%}" for side, v in e.tracked_share.items()) or "-"
        reasons = _Raw("<br>".join(_e(r) for r in e.reasons) or "-")
        rows.append([_td(_when(e.received_unix)), _td(e.episode_id), _td(e.collector), _td(e.location), _td(e.task),
                     _td(e.device or "-"), _td(_hms(e.duration_s) if e.duration_s is not None else "?", "n"),
                     _td(_size(e.bytes), "n"), _td(e.job or "-"), _td(e.result or "not processed yet", "result"),
                     _td(share, "share"), _td(reasons)])
        classes.append("rejected" if e.result == "rejected" else "")
    header = ["received", "episode", "collector", "location", "task", "device", "duration", "size", "latest job",
              "processing", "wrist tracked", "reasons"]
    shown = min(len(d.episodes), MAX_EPISODE_ROWS)
    note = f"<p class=\"note\">The newest {shown} of {len(d.episodes)} stored episodes.</p>" if shown < len(d.episodes) else ""
    return note + _table("episodes", header, rows, classes)


def render(d: DashboardData, viewer: str) -> str:
    """The whole page for `d`, seen by `viewer`."""
    if d.report_unix is not None:
        report = (f'<a id="report" href="{_e(REPORT_URL)}">Processing report</a> '
                  f'<span class="note">(written {_e(_when(d.report_unix))})</span>')
    else:
        report = '<span id="report">No processing report yet: <code>dexwild process</code> writes one into the store.</span>'
    body = [f"<h1>DexWild ingest: received episodes</h1><p>{report}</p>",
            (f'<p class="note">As of {_e(_when(d.generated_unix))} (refreshed every {REFRESH_S} s), for {_e(viewer)}. '
             "Episodes and groups count what is stored; days are when the server stored them.</p>"),
            "<h2>Totals</h2>", _totals(d),
            '<div class="grid">' + "".join(_group_table(k, d.groups[k]) for k in ("collector", "location", "task", "day"))
            + "</div>"]
    if d.reasons:
        body += ["<h2>Processing rejections, by reason</h2>",
                 _table("reasons", ["reason", "episodes"], [[_td(r), _td(n, "n")] for r, n in d.reasons])]
    body.append("<h2>Last errors</h2>")
    if d.errors:
        body.append(_table("errors", ["when", "what", "episode", "error"],
                           [[_td(_when(x.unix)), _td(x.what), _td(x.episode_id), _td(x.text)] for x in d.errors],
                           ["bad"] * len(d.errors)))
    else:
        body.append('<p id="errors">None.</p>')
    if d.uploads:
        rows = [[_td(_when(u["last_write_unix"])), _td(u["episode_id"]), _td(u["role"]), _td(u["device"]),
                 _td(" / ".join(u["labels"].get(k, "") for k in ("collector", "location", "task"))),
                 _td(f"{_size(u['offset'])} of {_size(u['length'])}", "n")] for u in d.uploads]
        body += ["<h2>Uploads in progress</h2>",
                 _table("uploads", ["last write", "episode", "file", "device", "collector / location / task",
                                    "received"], rows)]
    body += ["<h2>Episodes</h2>", _episode_rows(d)]
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><meta http-equiv="refresh" content="{REFRESH_S}">'
            f"<title>DexWild ingest dashboard</title><style>{_STYLE}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")
