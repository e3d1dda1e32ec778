"""Colours, sizes and words the collector sees: one place, so the collector sheet can match."""
from __future__ import annotations

from contract.quality import QualityThresholds

OK, WARN, LOST, IDLE, REC = "#2e7d32", "#ef6c00", "#c62828", "#546e7a", "#d50000"
# A sensor that stops delivering is as bad for the episode as one unplugged: both are red, the word
# says which. Amber (WARN) is for banners about commands and other non-sensor problems.
STATE_COLOURS = {"ok": OK, "stale": LOST, "disconnected": LOST}
STATE_WORDS = {"ok": "OK", "stale": "NO DATA", "disconnected": "DISCONNECTED"}
# Sizes in pixels, not points: the rig's screen is read at arm's length whatever DPI it reports.
FONT_PX = 16  # every word the collector reads: status, tiles, card, captions (the least readable size)
BIG_FONT_PX = 24  # the REC bar and START/STOP
TOUCH_PX = 64  # height of the main buttons
TOUCH_MIN_PX = 48  # the least anything a finger has to hit may be (dropdown rows included)
START_PX = 80  # START/STOP and the REC bar beside it
TRACKED_SHARE_NEEDED = QualityThresholds.min_tracked_share  # the server rejects episodes tracked less (contract/quality.py)
BUTTON, BUTTON_EDGE = "#cfd8dc", "#546e7a"  # an enabled button: filled, solid dark edge
DISABLED_TEXT, DISABLED_FILL, DISABLED_EDGE = "#9e9e9e", "#fafafa", "#bdbdbd"  # disabled: pale, dashed edge, italic

SHEET = f"""
QWidget {{ font-size: {FONT_PX}px; }}
QFrame#tile QLabel#tileName {{ font-weight: bold; }}
QPushButton {{ min-height: {TOUCH_PX}px; padding: 4px 8px; border-radius: 8px; color: black;
               background: {BUTTON}; border: 2px solid {BUTTON_EDGE}; }}
QPushButton:disabled {{ color: {DISABLED_TEXT}; background: {DISABLED_FILL}; border: 2px dashed {DISABLED_EDGE};
                        font-style: italic; }}
QPushButton#startStop {{ font-size: {BIG_FONT_PX}px; font-weight: bold; min-height: {START_PX}px; color: white; }}
QComboBox {{ min-height: {TOUCH_MIN_PX}px; }}
QComboBox QAbstractItemView::item {{ min-height: {TOUCH_MIN_PX}px; }}
QLabel#banner {{ padding: 8px; border-radius: 6px; color: white; font-weight: bold; }}
"""

_SIDES = {"left": "L", "right": "R"}
TILE_NAME_CHARS = 12  # "Tracking cam": longer names are cut (the tile's tooltip has the whole name)


def human_name(device_name: str) -> str:
    """right_palm_thumb -> 'Right palm thumb' (what the collector reads on banners and tooltips)."""
    return device_name.replace("_", " ").strip().capitalize()


def _short(words: list[str]) -> str:
    words = [_SIDES.get(words[0], words[0])] + words[1:] if words else words
    text = " ".join(words)
    return text[:1].upper() + text[1:]


def tile_name(device_name: str) -> str:
    """A sensor tile's name, one short line, distinct for each of a rig's devices:
    right_palm_thumb -> 'R thumb cam', left_glove -> 'L glove', tracking -> 'Tracking cam'."""
    words = device_name.replace("-", "_").split("_")
    words = [w for w in words if w]
    if "palm" in words:  # a palm camera: its side and role say which
        words = [w for w in words if w != "palm"] + ["cam"]
    elif words == ["tracking"]:
        words = ["tracking", "cam"]
    name = _short(words)
    return name if len(name) <= TILE_NAME_CHARS else name[:TILE_NAME_CHARS - 1] + "\u2026"


def preview_name(topic: str) -> str:
    """The caption on a palm camera's preview: /left/palm/thumb/image -> 'L thumb'."""
    parts = [p for p in topic.split("/") if p and p not in ("palm", "image")]
    return _short(parts)
