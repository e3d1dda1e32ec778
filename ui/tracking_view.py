"""The tracking camera's view, opened from the window's "Show tracking camera".

It covers most of an 800x480 screen, so it carries what the collector must not lose sight of: the
REC bar with the time, and per hand whether the cube is TRACKED or NOT SEEN with what to do
("turn the wrist so the cube faces the camera", "step back into view"). Outlines and the LEFT /
RIGHT names are drawn on the frame itself (ui/previews.py, found on the frame shown).
"""
from __future__ import annotations

from PySide6.QtCore import Qt
from PySide6.QtWidgets import QDialog, QHBoxLayout, QLabel, QPushButton, QVBoxLayout, QWidget

from ui import style
from ui.previews import cube_hint
from ui.widgets import BADGE_GAP_PX, ImageView, RecordingIndicator

VIEW_W, VIEW_H = 512, 288  # 16:9, the least: leaves room for the side column on an 800x480 screen
SIDE_PX = 232  # the side column: REC bar, a badge per hand, Close


class TrackingViewDialog(QDialog):
    def __init__(self, parent: QWidget, sides: tuple[str, ...] = ()) -> None:
        super().__init__(parent)
        self.setWindowTitle("Tracking camera")
        lay = QHBoxLayout(self)
        self.view = ImageView(VIEW_W, VIEW_H)
        lay.addWidget(self.view)
        side = QVBoxLayout()
        side.setSpacing(BADGE_GAP_PX)
        self.indicator = RecordingIndicator()
        side.addWidget(self.indicator)
        self.cube_labels: dict[str, QLabel] = {}
        for s in sides:
            label = QLabel()
            label.setWordWrap(True)
            label.setFixedWidth(SIDE_PX)
            label.setMinimumHeight(style.TOUCH_MIN_PX)
            self.cube_labels[s] = label
            side.addWidget(label)
        side.addStretch(1)
        self.indicator.setFixedWidth(SIDE_PX)
        close = QPushButton("Close")
        close.setFocusPolicy(Qt.NoFocus)  # keys go to the view, which hands the pedal's to the window
        close.clicked.connect(self.close)
        side.addWidget(close)
        lay.addLayout(side)
        self._shown: dict[str, str] = {}

    def show_over(self, window: QWidget) -> None:
        """Shown over the whole of `window` (the screen, on the rig): the picture takes the room."""
        self.setGeometry(window.geometry())
        self.show()

    def show_cubes(self, cubes: dict[str, tuple[bool, tuple[float, float] | None]]) -> None:
        """Per hand, from the frame shown: TRACKED, or NOT SEEN with what to do."""
        for s, label in self.cube_labels.items():
            seen, last_at = cubes.get(s, (False, None))
            hint = cube_hint(seen, last_at)
            text = f"{s.capitalize()} cube: TRACKED" if seen else f"{s.capitalize()} cube: NOT SEEN: {hint}"
            if self._shown.get(s) != text:
                self._shown[s] = text
                label.setText(text)
                label.setStyleSheet(f"background: {style.OK if seen else style.LOST}; color: white; "
                                    "border-radius: 6px; padding: 4px; font-weight: bold;")
