"""Plain-text tables of episodes for the terminal."""
from __future__ import annotations

from recorder.store import StoredEpisode


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in rows + [header]) for i in range(len(header))]
    fmt = "  ".join(f"{{:{'<' if i == 0 else '>'}{w}}}" for i, w in enumerate(widths))
    lines = [fmt.format(*header), fmt.format(*["-" * w for w in widths])]
    lines += [fmt.format(*r) for r in rows]
    return "\n".join(lines)


def episodes_table(entries: list[StoredEpisode]) -> str:
    """One line per episode."""
    rows = []
    for e in entries:
        m = e.manifest
        rows.append([
            m.episode_id, m.status + (" (trash)" if m.deleted else ""), f"{m.duration_s:.2f}",
            str(sum(t["count"] for t in m.topics.values())), str(m.drops), f"{m.bytes / 1e6:.1f}",
            m.meta.get("collector", ""), m.meta.get("location", ""), m.meta.get("task", ""), m.sha256[:12],
        ])
    header = ["episode", "status", "dur s", "msgs", "drops", "MB", "collector", "location", "task", "sha256"]
    return _table(rows, header) if rows else "(no episodes)"


def episode_files_table(entries: list[StoredEpisode]) -> str:
    """Per episode file, one line per topic: counts, rates, drops; then duration and sha256 prefix."""
    blocks = []
    for e in entries:
        m = e.manifest
        rows = [
            [topic, str(t["count"]), f"{t['mean_rate_hz']:.1f}", str(t["drops"]), f"{t['max_gap_ms']:.1f}"]
            for topic, t in sorted(m.topics.items())
        ]
        head = (f"{m.file}  {m.status}  {m.duration_s:.2f} s  {m.bytes / 1e6:.1f} MB  "
                f"sha256 {m.sha256[:12]}  drops {m.drops}")
        blocks.append(head + "\n" + _table(rows, ["topic", "count", "rate Hz", "drops", "max gap ms"]))
    return "\n\n".join(blocks) if blocks else "(no episodes)"
