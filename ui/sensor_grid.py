"""The window's sensor column: a tile per device, in a grid that fits an 800x480 screen, and the
wrist tracking badges under it.

Tiles run in the rig's device order, three to a row (two for a rig of four or fewer), so a
bimanual rig reads one hand per row: L thumb cam, L pinky cam, L glove / R thumb cam, ... An
`extra` widget (the tracking camera's button) takes the rest of the last row, beside the tracking
camera's tile, or a row of its own when the last row is full: no height of its own on a bimanual
rig, whose tiles fill the column.
"""
from __future__ import annotations

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import QGridLayout, QPushButton, QVBoxLayout, QWidget

from contract.health import DeviceHealth
from recorder.messages import RecorderStatus
from ui.widgets import DeviceTile, TrackingPanel

GAP_PX = 4


def tile_columns(count: int) -> int:
    return 2 if count <= 4 else 3


class DeviceTiles(QWidget):
    def __init__(self, names: list[str], extra: QWidget | None = None, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        grid = QGridLayout(self)
        grid.setContentsMargins(0, 0, 0, 0)
        grid.setSpacing(GAP_PX)
        columns = tile_columns(len(names))
        self.tiles = {n: DeviceTile(n) for n in names}
        for i, tile in enumerate(self.tiles.values()):
            grid.addWidget(tile, i // columns, i % columns)
        for c in range(columns):
            grid.setColumnStretch(c, 1)  # the tiles share a wider screen's room evenly
        if extra is not None:
            used = len(names) % columns
            row = len(names) // columns  # the last row when it has room, else the next one
            grid.addWidget(extra, row, used, 1, columns - used)

    def update_health(self, devices: list[DeviceHealth]) -> None:
        for h in devices:
            if h.name in self.tiles:
                self.tiles[h.name].update_health(h)


class SensorColumn(QWidget):
    """The tiles, then (a rig with a tracking camera) the cube badges; `tracking_view_asked` when
    "Show tracking camera" is tapped (`show_tracking_button`, beside the tracking camera's tile)."""

    tracking_view_asked = Signal()

    def __init__(self, devices: list[str], sides: list[str], has_tracking: bool, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        self.tracking = TrackingPanel(sides) if has_tracking else None
        self.show_tracking_button: QPushButton | None = None
        if self.tracking is not None:
            self.show_tracking_button = QPushButton("Show tracking camera")
            self.show_tracking_button.setFocusPolicy(Qt.NoFocus)  # keys belong to the clicker/pedal
            self.show_tracking_button.clicked.connect(self.tracking_view_asked)
        self.tiles = DeviceTiles(devices, extra=self.show_tracking_button)
        lay.addWidget(self.tiles)
        if self.tracking is not None:
            lay.addWidget(self.tracking)
        lay.addStretch(1)

    def update_state(self, st: RecorderStatus, recording: bool) -> None:
        self.tiles.update_health(st.devices)
        if self.tracking is not None:
            self.tracking.update_state(st.tracking, recording)
