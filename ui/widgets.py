"""The main window's parts; each one is updated from a recorder status snapshot, nothing else."""
from __future__ import annotations

from PySide6.QtCore import QSize, Qt
from PySide6.QtGui import QFont, QFontMetrics, QImage, QPixmap
from PySide6.QtWidgets import QFrame, QGridLayout, QHBoxLayout, QLabel, QSizePolicy, QVBoxLayout, QWidget

from contract.health import DeviceHealth
from recorder.tracking_monitor import TrackingState
from ui import style


# A gap between readings is worth showing from this long (and at least 3 frame periods) on.
GAP_SHOWN_MS = 100.0
BADGE_GAP_PX = 8  # between the cube badges of a bimanual rig (one above the other)


def gap_text(h: DeviceHealth) -> str:
    """The tile's note on a recent stall (a hole in the data that is not a drop), e.g. "· gap 1.6 s";
    "" when there is none worth showing. Non-breaking spaces: it wraps as one piece."""
    periods_ms = 3 * 1000.0 / h.expected_hz if h.expected_hz > 0 else 0.0
    if h.max_gap_ms <= max(GAP_SHOWN_MS, periods_ms):
        return ""
    size = f"{h.max_gap_ms:.0f}\u00a0ms" if h.max_gap_ms < 1000 else f"{h.max_gap_ms / 1000:.1f}\u00a0s"
    return f"\u00b7\u00a0gap\u00a0{size}"


def _coloured(label: QLabel, colour: str) -> None:
    label.setStyleSheet(f"background: {colour}; color: white; border-radius: 6px; padding: 4px;")


class DeviceTile(QFrame):
    """One sensor: the whole tile takes the state's colour; name, state word, measured/expected rate
    and, after a stall, the longest recent gap between readings."""

    def __init__(self, name: str, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.device = name
        self.state = ""
        self.setObjectName("tile")
        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 3, 4, 3)  # narrow: three DISCONNECTED tiles side by side on 800 px
        lay.setSpacing(0)
        self.name_label = QLabel(style.tile_name(name))
        self.name_label.setObjectName("tileName")
        self.setToolTip(style.human_name(name))
        self.state_label = QLabel()
        self.rate_label = QLabel()
        self.rate_label.setWordWrap(True)  # "60 / 60 Hz · gap 1.6 s" does not fit the tile's width
        for w in (self.name_label, self.state_label, self.rate_label):
            lay.addWidget(w)

    def update_health(self, h: DeviceHealth) -> None:
        if h.state != self.state:
            self.state = h.state
            self.state_label.setText(style.STATE_WORDS.get(h.state, h.state.upper()))
            colour = style.STATE_COLOURS.get(h.state, style.LOST)
            self.setStyleSheet(f"QFrame#tile {{ background: {colour}; border-radius: 6px; }} "
                               "QFrame#tile QLabel { color: white; }")
        gap = gap_text(h)
        self.rate_label.setText(f"{h.rate_hz:.0f} / {h.expected_hz:.0f} Hz" + (f" {gap}" if gap else ""))


class RecordingIndicator(QLabel):
    """Unmistakable: a red bar with elapsed time while recording, grey READY otherwise."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setAlignment(Qt.AlignCenter)
        self.setMinimumHeight(56)
        self.recording = None  # show_state below sets the sheet (None differs from False)
        # As wide as the longest it says: the bar must not grow (and shift its row) when REC starts.
        font = QFont(self.font())
        font.setPixelSize(style.BIG_FONT_PX)
        font.setBold(True)
        self.setMinimumWidth(QFontMetrics(font).horizontalAdvance("\u25cf REC  88:88.8") + 24)
        self.show_state(False, 0.0)

    def show_state(self, recording: bool, elapsed_s: float) -> None:
        if recording:
            m, s = divmod(elapsed_s, 60)
            self.setText(f"\u25cf REC  {int(m):02d}:{s:04.1f}")
        else:
            self.setText("READY")
        if recording != self.recording:
            self.recording = recording
            colour = style.REC if recording else style.IDLE
            self.setStyleSheet(self._sheet(colour))

    @staticmethod
    def _sheet(colour: str) -> str:
        return (f"background: {colour}; color: white; font-size: {style.BIG_FONT_PX}px; font-weight: bold; "
                "border-radius: 8px;")


class TrackingPanel(QWidget):
    """Per hand: is the wrist cube seen right now, and the share of this episode it was seen."""

    def __init__(self, sides: list[str], parent: QWidget | None = None) -> None:
        super().__init__(parent)
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.setSpacing(BADGE_GAP_PX)  # the two hands' badges, one above the other, must not read as one
        self.seen: dict[str, bool | None] = {s: None for s in sides}
        self.labels: dict[str, QLabel] = {}
        self.shares: dict[str, QLabel] = {}
        for s in sides:
            row = QHBoxLayout()
            self.labels[s] = QLabel()
            self.labels[s].setMinimumHeight(36)
            self.shares[s] = QLabel()
            row.addWidget(self.labels[s])
            row.addWidget(self.shares[s], 1)
            lay.addLayout(row)
        self.warning = QLabel()
        self.warning.setWordWrap(True)
        self.warning.setStyleSheet(f"color: {style.LOST}; font-weight: bold;")
        lay.addWidget(self.warning)

    def update_state(self, st: TrackingState | None, recording: bool) -> None:
        low = []
        for side, label in self.labels.items():
            seen = bool(st and st.seen.get(side)) and st.frame_age_s is not None and st.frame_age_s < 1.0
            if seen != self.seen[side]:
                self.seen[side] = seen
                label.setText(f"{side.capitalize()} cube: {'TRACKED' if seen else 'NOT SEEN'}")
                _coloured(label, style.OK if seen else style.LOST)
            share = st.episode_share.get(side) if (st and recording) else None
            self.shares[side].setText("" if share is None else f"tracked {share:.0%} of this episode")
            if share is not None and share < style.TRACKED_SHARE_NEEDED:
                low.append(side)
        self.warning.setText(
            f"Cube tracked under {style.TRACKED_SHARE_NEEDED:.0%} of this episode ({', '.join(low)}): keep the wrist "
            "cube facing the tracking camera, or the episode will be rejected." if low else ""
        )


class ImageView(QLabel):
    """Shows an RGB numpy image (already decoded and scaled off the GUI thread), at least w x h and
    growing with the room the layout gives it (a 1280x800 screen shows bigger previews);
    `caption` names the camera on the picture ("L thumb")."""

    def __init__(self, w: int, h: int, caption: str = "", parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self._least = QSize(w, h)
        self.setMinimumSize(w, h)
        self.setSizePolicy(QSizePolicy.Expanding, QSizePolicy.Expanding)
        self.setAlignment(Qt.AlignCenter)
        self.setStyleSheet("background: #263238; color: #b0bec5;")
        self.setText("no image")
        self.caption: QLabel | None = None
        if caption:
            self.caption = QLabel(caption, self)
            self.caption.setObjectName("caption")
            # Its own sheet: the view's ("background: ...") would otherwise be the caption's too.
            self.caption.setStyleSheet("background: rgba(0, 0, 0, 160); color: white; padding: 0px 4px;")
            self.caption.move(0, 0)
        self.shown = 0  # frames shown (tests check previews are live)

    # The size asked for is the least one, whatever picture is shown: a picture scaled to the
    # view's size must not make the view ask for more (it would grow at every frame).
    def sizeHint(self) -> QSize:
        return self._least

    def minimumSizeHint(self) -> QSize:
        return self._least

    def resizeEvent(self, event) -> None:
        super().resizeEvent(event)
        if self.caption is not None:
            self.caption.adjustSize()

    def show_rgb(self, rgb) -> None:
        h, w = rgb.shape[:2]
        img = QImage(rgb.data, w, h, 3 * w, QImage.Format_RGB888)
        self.setPixmap(QPixmap.fromImage(img).scaled(self.width(), self.height(), Qt.KeepAspectRatio))
        self.shown += 1


class Thumbnails(QWidget):
    """The palm cameras' previews, in as many columns as make the pictures biggest in the room the
    layout gives: it asks for one row (the least), and four cameras go two by two where the height
    allows (a bimanual rig's column, a bigger screen)."""

    GAP_PX = 6

    def __init__(self, views: list[ImageView], parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.views = views
        self._grid = QGridLayout(self)
        self._grid.setContentsMargins(0, 0, 0, 0)
        self._grid.setSpacing(self.GAP_PX)
        self.columns = 0
        self._arrange(len(views))

    def _least(self) -> QSize:
        n = len(self.views)
        least = self.views[0].minimumSizeHint() if n else QSize(0, 0)
        return QSize(n * least.width() + (n - 1) * self.GAP_PX if n else 0, least.height())

    def sizeHint(self) -> QSize:
        return self._least()

    def minimumSizeHint(self) -> QSize:
        return self._least()

    def _arrange(self, columns: int) -> None:
        if columns == self.columns or not self.views:
            return
        self.columns = columns
        for v in self.views:
            self._grid.removeWidget(v)
        for i, v in enumerate(self.views):
            self._grid.addWidget(v, i // columns, i % columns)

    def _best_columns(self, width: int, height: int) -> int:
        n = len(self.views)
        least = self.views[0].minimumSizeHint()
        best, best_scale = n, 0.0
        for c in range(1, n + 1):
            rows = -(-n // c)
            w = (width - (c - 1) * self.GAP_PX) / c
            h = (height - (rows - 1) * self.GAP_PX) / rows
            if w < least.width() or h < least.height():
                continue
            scale = min(w / least.width(), h / least.height())  # how big a picture of the views' shape gets
            if scale > best_scale:
                best, best_scale = c, scale
        return best

    def resizeEvent(self, event) -> None:
        super().resizeEvent(event)
        if self.views:
            self._arrange(self._best_columns(self.width(), self.height()))


class Banners(QWidget):
    """Plain-language problems with what to do, most serious first."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self._lay = QVBoxLayout(self)
        self._lay.setContentsMargins(0, 0, 0, 0)
        self.texts: list[str] = []

    def set_banners(self, items: list[tuple[str, str]]) -> None:
        texts = [t for _, t in items]
        if texts == self.texts:
            return
        self.texts = texts
        while self._lay.count():
            w = self._lay.takeAt(0).widget()
            w.deleteLater()
        for colour, text in items:
            b = QLabel(text)
            b.setObjectName("banner")
            b.setWordWrap(True)
            b.setStyleSheet(f"background: {colour};")
            self._lay.addWidget(b)
        self.setVisible(bool(items))

    def place_over(self, root: QWidget) -> None:
        """Lie over the top of `root` (not in its layout): a banner must not push the buttons off
        an 800x480 screen."""
        if not self.isVisible():
            return
        width = root.width() - 16
        height = self._lay.heightForWidth(width) if self._lay.hasHeightForWidth() else self.sizeHint().height()
        self.setGeometry(8, 8, width, height)
        self.raise_()
