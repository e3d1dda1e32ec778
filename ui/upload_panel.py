"""The window's upload panel: what the recorder process's uploader is doing, in a line the collector
can read, a progress bar while it sends, and "Retry now" when it failed.

It shows recorder.messages.UploadView (plain data from the control socket's `gui_poll`), so ui/
needs no uploader/ code; None means no uploader is configured for this rig.
"""
from __future__ import annotations

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import QGridLayout, QLabel, QProgressBar, QPushButton, QWidget

from recorder.messages import UploadView
from ui import style

NOT_CONFIGURED = "Upload: not configured (see docs/UPLOAD.md)"
BAR_PX = 96
RETRY_MIN_PX = 48  # a finger's target, as for the other buttons (the sheet makes buttons taller still)
_COLOURS = {"failed": style.WARN, "done": style.OK}


def _mb(n: float) -> str:
    return f"{n / 1e6:.1f} MB"


def _rate(bps: float) -> str:
    return f"{bps / 1e6:.1f} MB/s" if bps >= 1e6 else f"{bps / 1e3:.0f} kB/s"


def _episodes(n: int) -> str:
    return f"{n} episode{'' if n == 1 else 's'}"


def upload_text(v: UploadView | None) -> str:
    """The panel's line for a view (also what tests read)."""
    if v is None:
        return NOT_CONFIGURED
    if v.phase == "elsewhere":
        return f"Upload: done by another uploader on this computer ({v.error})"
    if v.phase == "failed":
        text = f"Upload failed: {v.error or 'no reason given'}"
        if v.retry_in_s > 0:
            text += f"; trying again in {v.retry_in_s:.0f} s"
        elif v.failed:
            text += f"; {_episodes(v.failed)} waiting for Retry now"
        return text
    if v.phase == "uploading":
        share = v.bytes_done / v.bytes_total if v.bytes_total else 0.0
        text = (f"Uploading episode {min(v.batch_done + 1, v.batch_episodes)} of {v.batch_episodes}: "
                f"{_mb(v.bytes_done)} of {_mb(v.bytes_total)} ({share:.0%})")
        return text + (f", {_rate(v.rate_bps)}" if v.rate_bps > 0 else "")
    if v.phase == "unconfirmed":
        return f"Upload: {_episodes(v.unconfirmed)} sent, unconfirmed (not a dexwild server); kept on this computer"
    if v.phase == "queued":
        waiting = v.queued + v.uploading
        why = {"recording": ", paused while recording", "paused": ", paused"}.get(v.paused, "")
        return f"Upload: {_episodes(waiting)} queued{why}"
    if v.done == 0:
        return "Upload: nothing to upload yet"
    return f"Upload: done, {_episodes(v.done)} uploaded"


class UploadPanel(QWidget):
    """A line, a progress bar (shown while uploading) and Retry now (shown when failed).
    `retry_inline=False`: the owner lays the button out itself (the main window puts it in a row of
    buttons that is there anyway, so a failure costs no height on the rig's 480-pixel screen)."""

    retry_clicked = Signal()

    def __init__(self, parent: QWidget | None = None, *, retry_inline: bool = True) -> None:
        super().__init__(parent)
        self.view: UploadView | None = None
        lay = QGridLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        self.line = QLabel(NOT_CONFIGURED)
        self.line.setWordWrap(True)
        lay.addWidget(self.line, 0, 0)
        self.retry = QPushButton("Retry now")
        self.retry.setFocusPolicy(Qt.NoFocus)  # keys belong to the clicker/pedal, not to widgets
        self.retry.setMinimumHeight(RETRY_MIN_PX)
        self.retry.clicked.connect(self.retry_clicked)
        self.retry.hide()
        if retry_inline:
            lay.addWidget(self.retry, 0, 2)
        self.bar = QProgressBar()  # beside the line, not under it: no height of its own
        self.bar.setRange(0, 1000)
        self.bar.setTextVisible(False)
        self.bar.setFixedSize(BAR_PX, 12)
        self.bar.hide()
        lay.addWidget(self.bar, 0, 1)
        lay.setColumnStretch(0, 1)

    def text(self) -> str:
        return self.line.text()

    @property
    def phase(self) -> str | None:
        """The phase shown, None when not configured."""
        return self.view.phase if self.view is not None else None

    def show_view(self, v: UploadView | None) -> None:
        if v == self.view:
            return  # unchanged: no relayout at every redraw
        self.view = v
        self.line.setText(upload_text(v))
        colour = _COLOURS.get(v.phase) if v is not None and (v.phase != "done" or v.done) else None
        self.line.setStyleSheet(f"color: {colour}; font-weight: bold;" if colour else "")
        uploading = v is not None and v.phase == "uploading"
        if uploading:
            self.bar.setValue(round(1000 * v.bytes_done / v.bytes_total) if v.bytes_total else 0)
        self.bar.setVisible(uploading)
        self.retry.setVisible(v is not None and v.phase == "failed")
