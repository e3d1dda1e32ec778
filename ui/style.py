"""Colours, sizes and words the collector sees: one place, so the collector sheet can match."""
from __future__ import annotations

OK, WARN, LOST, IDLE, REC = "#2e7d32", "#ef6c00", "#c62828", "#546e7a", "#d50000"
# A sensor that stops delivering is as bad for the episode as one unplugged: both are red, the word
# says which. Amber (WARN) is for banners about commands and other non-sensor problems.
STATE_COLOURS = {"ok": OK, "stale": LOST, "disconnected": LOST}
STATE_WORDS = {"ok": "OK", "stale": "NO DATA", "disconnected": "DISCONNECTED"}
TOUCH_PX = 64  # minimum height of anything a finger has to hit
BIG_FONT_PT = 18
TRACKED_SHARE_NEEDED = 0.75  # the server rejects episodes with the wrist tracked less than this

SHEET = f"""
QWidget {{ font-size: 12pt; }}
QFrame#tile QLabel {{ font-size: 10pt; font-weight: bold; }}
QPushButton {{ min-height: {TOUCH_PX}px; padding: 4px 16px; border-radius: 8px; background: #eceff1; }}
QPushButton:disabled {{ color: #9e9e9e; }}
QPushButton#startStop {{ font-size: {BIG_FONT_PT}pt; font-weight: bold; min-height: 80px; color: white; }}
QComboBox {{ min-height: 44px; }}
QLabel#banner {{ padding: 8px; border-radius: 6px; color: white; font-weight: bold; }}
"""


def human_name(device_name: str) -> str:
    """right_palm_thumb -> 'Right palm thumb' (what the collector reads on tiles and banners)."""
    return device_name.replace("_", " ").strip().capitalize()
