"""Colours, sizes and words the collector sees: one place, so the collector sheet can match."""
from __future__ import annotations

from contract.quality import QualityThresholds

OK, WARN, LOST, IDLE, REC = "#2e7d32", "#ef6c00", "#c62828", "#546e7a", "#d50000"
# A sensor that stops delivering is as bad for the episode as one unplugged: both are red, the word
# says which. Amber (WARN) is for banners about commands and other non-sensor problems.
STATE_COLOURS = {"ok": OK, "stale": LOST, "disconnected": LOST}
STATE_WORDS = {"ok": "OK", "stale": "NO DATA", "disconnected": "DISCONNECTED"}
TOUCH_PX = 64  # height of the main buttons
TOUCH_MIN_PX = 48  # the least anything a finger has to hit may be (dropdown rows included)
BIG_FONT_PT = 18
TRACKED_SHARE_NEEDED = QualityThresholds.min_tracked_share  # the server rejects episodes tracked less (contract/quality.py)

SHEET = f"""
QWidget {{ font-size: 12pt; }}
QFrame#tile QLabel {{ font-size: 10pt; font-weight: bold; }}
QPushButton {{ min-height: {TOUCH_PX}px; padding: 4px 16px; border-radius: 8px; background: #eceff1; }}
QPushButton:disabled {{ color: #9e9e9e; }}
QPushButton#startStop {{ font-size: {BIG_FONT_PT}pt; font-weight: bold; min-height: 80px; color: white; }}
QComboBox {{ min-height: {TOUCH_MIN_PX}px; }}
QComboBox QAbstractItemView::item {{ min-height: {TOUCH_MIN_PX}px; }}
QLabel#banner {{ padding: 8px; border-radius: 6px; color: white; font-weight: bold; }}
"""


def human_name(device_name: str) -> str:
    """right_palm_thumb -> 'Right palm thumb' (what the collector reads on tiles and banners)."""
    return device_name.replace("_", " ").strip().capitalize()


def tile_name(device_name: str) -> str:
    """The sensor tile's name, short enough for one line of a tile: right_palm_thumb -> 'Right thumb'
    (the palm goes without saying: thumb and pinky are the palm cameras), right_glove -> 'Right glove'.
    Each of a rig's cameras keeps a name of its own (both right palm cameras read 'Right palm' once)."""
    words = device_name.replace("_", " ").split()
    if len(words) == 3 and words[1] == "palm":
        words = [words[0], words[2]]
    return " ".join(words).capitalize()
