"""Whether an episode will be kept for training: the one definition the server's filter
(trainer/process/episode.py) and the collector's window (the last-episode card, the counter) share.

The server judges from the file (its own wrist tracking, the glove stream's timestamps); the
recorder judges the same thresholds from its live estimates (the tracking check samples frames at
about 8 Hz, the glove gap comes from the writer's per-topic health), so its verdict is a forecast
and the server stays the judge. Defaults are the DexWild release's filter (wrist tracked in at least
75% of the episode) plus ours (at least 2 s long, no glove silence over 0.25 s).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

PASS, REJECT = "pass", "reject"
LIVE_CHECK = "live_check"  # the manifest `extra` key where the recorder keeps its estimates


@dataclass(frozen=True, kw_only=True)
class QualityThresholds:
    min_tracked_share: float = 0.75  # DexWild: wrist tracked in at least 75% of the episode
    min_duration_s: float = 2.0
    max_glove_gap_s: float = 0.25  # a longer silence of the glove is a dropout


def too_short(duration_s: float, th: QualityThresholds) -> str | None:
    """The reason an episode is too short, None when it is long enough."""
    if duration_s < th.min_duration_s:
        return f"too short: {duration_s:.1f} s < {th.min_duration_s} s"
    return None


def poorly_tracked(side: str, share: float, th: QualityThresholds) -> str | None:
    if share < th.min_tracked_share:
        return f"wrist tracked in only {share:.0%} of the episode ({side}; needs {th.min_tracked_share:.0%})"
    return None


def glove_dropout(side: str, gap_s: float, th: QualityThresholds) -> str | None:
    if gap_s > th.max_glove_gap_s:
        return f"glove dropouts: {gap_s:.2f} s without glove data ({side})"
    return None


@dataclass(frozen=True)
class Verdict:
    status: str  # pass | reject
    reasons: tuple[str, ...] = ()  # the server's words, one per failed check
    tracked_share: dict[str, float] = field(default_factory=dict)  # per side, the figures judged
    duration_s: float = 0.0

    @property
    def passes(self) -> bool:
        return self.status == PASS

    def to_dict(self) -> dict[str, Any]:
        return {"status": self.status, "reasons": list(self.reasons), "tracked_share": dict(self.tracked_share),
                "duration_s": self.duration_s}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Verdict:
        """After a JSON round trip; ValueError in one line when it is not a verdict."""
        try:
            status = str(data["status"])
            if status not in (PASS, REJECT):
                raise ValueError(f"status {status!r} is not {PASS!r} or {REJECT!r}")
            return cls(status, tuple(str(r) for r in data.get("reasons", ())),
                       {str(k): float(v) for k, v in dict(data.get("tracked_share", {})).items()},
                       float(data.get("duration_s", 0.0)))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise ValueError(f"not an episode verdict ({type(e).__name__}: {e})") from None


def judge(duration_s: float, tracked_share: Mapping[str, float | None], glove_gap_s: Mapping[str, float | None],
          th: QualityThresholds | None = None) -> Verdict:
    """The verdict on one episode from its summary figures. A side whose figure is None (no
    tracking camera, no glove) is not judged on it; a too-short episode is judged on nothing else,
    as the server stops there."""
    th = th or QualityThresholds()
    shares = {s: float(v) for s, v in tracked_share.items() if v is not None}
    short = too_short(duration_s, th)
    if short:
        return Verdict(REJECT, (short,), shares, duration_s)
    reasons = [r for s, v in shares.items() if (r := poorly_tracked(s, v, th))]
    reasons += [r for s, g in glove_gap_s.items() if g is not None and (r := glove_dropout(s, float(g), th))]
    return Verdict(REJECT if reasons else PASS, tuple(reasons), shares, duration_s)


def manifest_verdict(duration_s: float, extra: Mapping[str, Any], th: QualityThresholds | None = None) -> Verdict:
    """The recorder's verdict kept in a manifest's `extra`; an episode without one (recovered after a
    crash, written by another program) is judged on its length alone."""
    data = extra.get(LIVE_CHECK) if isinstance(extra, Mapping) else None
    if isinstance(data, Mapping) and "verdict" in data:
        try:
            return Verdict.from_dict(data["verdict"])
        except ValueError:
            pass  # a damaged forecast: judged again below
    return judge(duration_s, {}, {}, th)
