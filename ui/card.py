"""The last-episode card: what the collector reads after STOP, before the next episode.

It shows the shared verdict (contract/quality.py: the server's thresholds) on the recorder's
estimates, in red with what to do when the episode will be rejected, so that an episode the server
would throw away is deleted on the spot instead of counted. The recorder's tracked share samples
frames at about 8 Hz: the card says it is an estimate, and the server stays the judge.
"""
from __future__ import annotations

import re
from datetime import datetime, timezone

from recorder.messages import EpisodeSummary
from ui import style

_ID = re.compile(r".*-(\d{8}T\d{6}Z)-(\d+)$")  # <rig id>-<session start, UTC>-<number> (recorder/messages.py)

KEY_WORDS = {"page_up": "Page Up", "page_down": "Page Down", "space": "Space", "enter": "Enter"}


def delete_words(trigger_keys: dict[str, str]) -> str:
    """How to delete with the pedal/clicker: "Press Page Up twice" (open the question, answer Yes)."""
    key = next((k for k, a in trigger_keys.items() if a == "delete_last"), None)
    if key is None:
        return "Tap Delete last"
    return f"Press {KEY_WORDS.get(key, key.upper() if len(key) == 1 else key)} twice"


def short_id(episode_id: str) -> str:
    """An episode id for display: its session's start in local time and its number, "14:03 #002";
    ids of another form (another program's) are shown whole."""
    m = _ID.match(episode_id)
    if not m:
        return episode_id
    start = datetime.strptime(m.group(1), "%Y%m%dT%H%M%SZ").replace(tzinfo=timezone.utc).astimezone()
    return f"{start:%H:%M} #{int(m.group(2)):03d}"


def _shares(last: EpisodeSummary) -> str:
    return ", ".join(f"{s} {v:.0%}" for s, v in last.tracked_share.items() if v is not None)


def card(last: EpisodeSummary | None, how_to_delete: str, deleted: str = "") -> tuple[str, str]:
    """(text, colour) of the card, two lines: the verdict with what to do, then which episode.
    `deleted`: the episode the collector just deleted (said first; the card shows the one before)."""
    if last is None:
        if deleted:
            return f"Deleted {short_id(deleted)} (Undo delete brings it back).\nNo earlier episode here.", "black"
        return "No episode yet: press the pedal to start.", "black"
    facts = f"{last.duration_s:.1f} s" + (f", {last.status}" if last.status != "complete" else "") + \
        (f" ({last.stop_reason})" if last.stop_reason else "")
    shares = _shares(last)
    if shares:
        facts += f", cube seen {shares} (recorder's estimate)"
    v = last.verdict
    which = f"Last: {short_id(last.episode_id)} \u00b7 {facts}"
    if deleted:
        state = "will be rejected" if v is not None and not v.passes else "kept"
        return f"Deleted {short_id(deleted)} (Undo delete brings it back). Before it, {state}:\n{which}", \
            style.LOST if state != "kept" else "black"
    if v is None:
        return which, "black"
    if v.passes:
        return f"Will be kept (the server checks again).\n{which}", style.OK
    return f"Will be rejected: {_why(last)}. {how_to_delete} to delete.\n{which}", style.LOST


def _why(last: EpisodeSummary) -> str:
    """The first failed check in a few words: "69% tracked", "too short (0.3 s)", "glove dropouts"."""
    v = last.verdict
    assert v is not None
    first = v.reasons[0] if v.reasons else "fails the server's checks"
    if first.startswith("too short"):
        return f"too short ({last.duration_s:.1f} s)"
    if first.startswith("wrist tracked"):
        low = [f"{share:.0%} tracked" + (f" ({s})" if len(v.tracked_share) > 1 else "")
               for s, share in v.tracked_share.items() if f"({s};" in " ".join(v.reasons)]
        return ", ".join(low)
    if first.startswith("glove dropouts"):
        return "the glove stopped sending data (" + first.split("(")[-1]
    return first
