"""The dashboard's page: the figures it shows (DashboardData, which trainer/ingest/dashboard.py
gathers from the store and serves) and `render`, which turns them into one HTML page. Every value is
escaped (labels and reasons are text from devices and files); the page has no script."""
from __future__ import annotations

import html
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

MAX_EPISODE_ROWS = 500  # the episode table shows the newest; the totals and groups count every episode
REFRESH_S = 60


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


def render(d: DashboardData, viewer: str, report_url: str) -> str:
    """The whole page for `d`, seen by `viewer`; `report_url`: where the processing report is served."""
    if d.report_unix is not None:
        report = (f'<a id="report" href="{_e(report_url)}">Processing report</a> '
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
