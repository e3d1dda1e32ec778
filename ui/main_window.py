"""The collector's window: session, sensors, tracking, recording, delete/undo, previews, upload.

The window is a client of a recorder (recorder/client.py): in the field one in its own process,
reached over its control socket, so closing or crashing the window leaves a recording going.
Everything shown comes from status snapshots, redrawn by a 10 Hz timer; every command and key goes
through CommandRunner and frames through PreviewWorker, so the GUI thread does no device, disk or
socket I/O and never waits for any.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtGui import QKeyEvent
from PySide6.QtWidgets import (
    QComboBox,
    QDialog,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QMainWindow,
    QMessageBox,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

from contract import topics
from recorder.client import LocalClient, RecorderClient
from recorder.disk import free_text
from recorder.messages import RecorderStatus
from recorder.recorder import Recorder
from ui import style
from ui.commands import CommandRunner
from ui.previews import PreviewWorker
from ui.upload_panel import UploadPanel
from ui.widgets import Banners, DeviceTiles, ImageView, RecordingIndicator, TrackingPanel

REFRESH_MS = 100
_QT_KEYS = {
    Qt.Key_PageDown: "page_down", Qt.Key_PageUp: "page_up", Qt.Key_Space: "space", Qt.Key_Return: "enter",
    Qt.Key_Enter: "enter", Qt.Key_Escape: "esc", Qt.Key_Tab: "tab", Qt.Key_Up: "up", Qt.Key_Down: "down",
    Qt.Key_Left: "left", Qt.Key_Right: "right", Qt.Key_Home: "home", Qt.Key_End: "end",
    Qt.Key_MediaPlay: "media_play_pause", Qt.Key_MediaNext: "media_next", Qt.Key_MediaPrevious: "media_previous",
}


@dataclass(kw_only=True)
class GuiSettings:
    collectors: list[str]
    locations: list[str]
    tasks: list[str]
    trigger_keys: dict[str, str]
    debounce_s: float = 0.3
    palm_rotations: dict[str, int] = field(default_factory=dict)  # palm image topic -> mounting rotation
    session_file: Path | None = None  # where the last collector/location/task choice is remembered


def load_last_session(path: Path | None) -> dict[str, str]:
    try:
        return json.loads(path.read_text()) if path else {}
    except (OSError, ValueError):
        return {}


class TrackingViewDialog(QDialog):
    def __init__(self, parent: QWidget) -> None:
        super().__init__(parent)
        self.setWindowTitle("Tracking camera")
        lay = QVBoxLayout(self)
        self.view = ImageView(640, 360)
        lay.addWidget(self.view)
        close = QPushButton("Close")
        close.clicked.connect(self.close)
        lay.addWidget(close)


class MainWindow(QMainWindow):
    quit_requested = Signal()

    def __init__(self, client: RecorderClient | Recorder, settings: GuiSettings, *,
                 session_from_recorder: bool = False) -> None:
        """`client`: the recorder to show (a Recorder in this process is wrapped in a LocalClient).
        `session_from_recorder`: the combos show the recorder's collector, location and task (a
        window attaching to a recorder that runs already) instead of the last choice remembered."""
        super().__init__()
        if isinstance(client, Recorder):
            client = LocalClient(client, settings.trigger_keys, settings.debounce_s, settings.palm_rotations)
        self.client = client
        self.settings = settings
        info = client.info
        self.trigger_keys = dict(info.trigger_keys or settings.trigger_keys)  # the recorder maps them
        self.palm_rotations = dict(info.palm_rotations or settings.palm_rotations)
        self.runner = CommandRunner(client, self)
        self.runner.done.connect(self._command_done)
        self.previews = PreviewWorker(client, self.palm_rotations)
        self.deleted: list[str] = []  # episodes this window moved to the trash, newest last (undo)
        self.command_error = ""
        self.confirm_box: QMessageBox | None = None
        self.tracking_view: TrackingViewDialog | None = None
        self.last_status: RecorderStatus | None = None
        self.setWindowTitle(f"DexWild recorder: {info.rig_id}")
        self.setStyleSheet(style.SHEET)
        self.resize(800, 480)
        self._build()
        self._attached = client.attach_count()
        if session_from_recorder:
            self._take_recorder_session(client.status())
        else:
            self._apply_last_session()
        self.timer = QTimer(self)
        self.timer.timeout.connect(self.refresh)
        self.timer.start(REFRESH_MS)
        self.previews.start()
        self.refresh()

    # ---- layout ------------------------------------------------------------------------------
    def _combo(self, items: list[str]) -> QComboBox:
        c = QComboBox()
        c.addItems(items)
        c.setSizeAdjustPolicy(QComboBox.AdjustToMinimumContentsLengthWithIcon)
        c.setMinimumContentsLength(6)
        c.setFocusPolicy(Qt.NoFocus)  # keys belong to the clicker/pedal, not to widgets
        c.currentTextChanged.connect(self._session_changed)
        return c

    def _button(self, text: str, slot) -> QPushButton:
        b = QPushButton(text)
        b.setFocusPolicy(Qt.NoFocus)
        b.clicked.connect(slot)
        return b

    def _build(self) -> None:
        s = self.settings
        root = QWidget()
        outer = QVBoxLayout(root)
        outer.setContentsMargins(8, 8, 8, 8)
        self.banners = Banners()
        outer.addWidget(self.banners)

        session = QHBoxLayout()
        self.collector = self._combo(s.collectors)
        self.location = self._combo(s.locations)
        self.task = self._combo(s.tasks)
        for combo, tip in ((self.collector, "Collector"), (self.location, "Location"), (self.task, "Task")):
            combo.setToolTip(tip)
            session.addWidget(combo, 1)
        self.counter = QLabel()
        self.counter.setStyleSheet("font-weight: bold;")
        session.addWidget(self.counter)
        outer.addLayout(session)

        body = QHBoxLayout()
        left = QVBoxLayout()
        self.indicator = RecordingIndicator()
        left.addWidget(self.indicator)
        self.start_stop = self._button("START", lambda: self.runner.run("toggle"))
        self.start_stop.setObjectName("startStop")
        left.addWidget(self.start_stop)
        row = QHBoxLayout()
        self.delete_button = self._button("Delete last", self.ask_delete_last)
        self.undo_button = self._button("Undo delete", self.undo_delete)
        row.addWidget(self.delete_button)
        row.addWidget(self.undo_button)
        # The recorder process's uploader (client.upload_state); its Retry now, shown only when an
        # upload failed, sits in this row so that it takes no height of its own.
        self.upload_panel = UploadPanel(retry_inline=False)
        self.upload_panel.retry_clicked.connect(lambda: self.runner.run("upload_retry"))
        row.addWidget(self.upload_panel.retry)
        left.addLayout(row)
        self.last_label = QLabel()
        self.last_label.setWordWrap(True)
        left.addWidget(self.last_label)
        self.palm_views: dict[str, ImageView] = {}
        if self.palm_rotations:
            previews = QGridLayout()  # two per row: one hand's thumb and pinky cameras side by side
            small = len(self.palm_rotations) > 2
            for i, topic in enumerate(self.palm_rotations):
                self.palm_views[topic] = ImageView(80, 60) if small else ImageView(128, 96)
                previews.addWidget(self.palm_views[topic], i // 2, i % 2)
            previews.setColumnStretch(2, 1)
            left.addLayout(previews)
        self.upload_label = self.upload_panel.line
        left.addWidget(self.upload_panel)
        left.addStretch(1)
        body.addLayout(left, 5)

        right = QVBoxLayout()
        info = self.client.info
        names = list(info.devices)
        self.tiles = DeviceTiles(names, columns=2 if len(names) <= 4 else 4)
        sensors = QGroupBox("Sensors")
        QVBoxLayout(sensors).addWidget(self.tiles)
        right.addWidget(sensors)
        self.tracking = TrackingPanel(list(info.sides)) if info.has_tracking else None
        if self.tracking is not None:
            box = QGroupBox("Wrist tracking")
            lay = QVBoxLayout(box)
            lay.addWidget(self.tracking)
            self.show_tracking_button = self._button("Show tracking camera", self.show_tracking_view)
            lay.addWidget(self.show_tracking_button)
            right.addWidget(box)
        right.addStretch(1)
        body.addLayout(right, 6)
        outer.addLayout(body, 1)
        self.setCentralWidget(root)

    def _apply_last_session(self) -> None:
        last = load_last_session(self.settings.session_file)
        for combo, key in ((self.collector, "collector"), (self.location, "location"), (self.task, "task")):
            if last.get(key) in [combo.itemText(i) for i in range(combo.count())]:
                combo.blockSignals(True)
                combo.setCurrentText(last[key])
                combo.blockSignals(False)
        self._session_changed()

    def _take_recorder_session(self, st: RecorderStatus) -> None:
        """Show the recorder's collector, location and task (added to a list that lacks them)."""
        for combo, value in ((self.collector, st.collector), (self.location, st.location), (self.task, st.task)):
            combo.blockSignals(True)
            if value not in [combo.itemText(i) for i in range(combo.count())]:
                combo.addItem(value)
            combo.setCurrentText(value)
            combo.blockSignals(False)

    # ---- commands ----------------------------------------------------------------------------
    def _window_action(self, action: str) -> None:
        """A trigger action the recorder left for the window (see recorder/trigger_dispatch.py)."""
        if action == "quit":
            self.close()
        elif action == "delete_last":
            self.ask_delete_last()

    def keyPressEvent(self, event: QKeyEvent) -> None:
        name = _QT_KEYS.get(event.key()) or (event.text().lower() if event.text().isprintable() and event.text() else None)
        if name is None or name not in self.trigger_keys:
            super().keyPressEvent(event)
            return
        self.runner.press(name)  # the recorder debounces it with the pedal's presses

    def _session_changed(self, *_: object) -> None:
        choice = {"collector": self.collector.currentText(), "location": self.location.currentText(), "task": self.task.currentText()}
        path = self.settings.session_file

        def apply() -> None:
            self.client.perform("set_session", choice)
            if path is not None:
                path.write_text(json.dumps(choice))

        self.runner.call("session", apply)

    def ask_delete_last(self) -> None:
        st = self.client.status()
        if st.deletable is None:
            self.command_error = "Nothing to delete: no episode recorded in this session (or recording now)."
            return
        length = f" ({st.last_episode.duration_s:.1f} s)" if st.last_episode and st.last_episode.episode_id == st.deletable else ""
        box = QMessageBox(QMessageBox.Warning, "Delete last episode",
                          f"Delete episode {st.deletable}{length}?\nIt goes to the trash and can be restored.",
                          QMessageBox.Yes | QMessageBox.Cancel, self)
        box.setDefaultButton(QMessageBox.Cancel)
        episode_id = st.deletable
        box.finished.connect(lambda result: self._delete_answered(result, episode_id))
        self.confirm_box = box
        box.open()  # not exec(): the window keeps redrawing while the question is open

    def _delete_answered(self, result: int, episode_id: str) -> None:
        self.confirm_box = None
        if result == QMessageBox.Yes and self.client.status().deletable == episode_id:
            self.runner.run("delete_last")

    def undo_delete(self) -> None:
        if self.deleted:
            self.runner.run("restore", {"episode_id": self.deleted[-1]})

    def show_tracking_view(self) -> None:
        if self.tracking_view is None:
            self.tracking_view = TrackingViewDialog(self)
            self.tracking_view.finished.connect(self._tracking_view_closed)
        self.previews.tracking_enabled = True
        self.tracking_view.show()

    def _tracking_view_closed(self, *_: object) -> None:
        self.previews.tracking_enabled = False

    def _command_done(self, action: str, ok: bool, text: str) -> None:
        if ok and action == "key" and not text:
            pass  # a key the recorder debounced: nothing happened, nothing to clear
        elif ok:
            self.command_error = ""
            if action == "delete_last":
                self.deleted.append(text)
            elif action == "restore" and text in self.deleted:
                self.deleted.remove(text)
        else:
            self.command_error = text
        self.refresh()

    # ---- redraw ------------------------------------------------------------------------------
    def refresh(self) -> None:
        st = self.client.status()
        self.last_status = st
        gone = self.client.problem()
        if self.client.attach_count() != self._attached:  # a recorder (re)attached: show its state
            self._attached = self.client.attach_count()
            self._take_recorder_session(st)
            self.command_error = ""  # what failed while it was away
        for action in self.client.take_pending():
            self._window_action(action)
        recording = st.state == "recording" and not gone
        self.indicator.show_state(recording, st.elapsed_s)
        if gone:
            self.indicator.setText("NO RECORDER")
        self.start_stop.setText("STOP" if recording else "START")
        self.start_stop.setStyleSheet(f"background: {style.LOST if recording else style.OK};")
        for combo in (self.collector, self.location, self.task):
            combo.setEnabled(not recording)
        self.delete_button.setEnabled(st.deletable is not None)
        self.undo_button.setEnabled(bool(self.deleted) and not recording)
        self.counter.setText(f"{st.count_at_location} / {st.episodes_target} at {st.location}")
        last = st.last_episode
        if last is not None:
            shares = ", ".join(f"{s} {v:.0%}" for s, v in last.tracked_share.items() if v is not None)
            self.last_label.setText(
                f"Last: {last.episode_id}\n{last.duration_s:.1f} s, {last.status}"
                + (f", cube tracked {shares}" if shares else "") + (f" ({last.stop_reason})" if last.stop_reason else "")
            )
        self.tiles.update_health(st.devices)
        if self.tracking is not None:
            self.tracking.update_state(st.tracking, recording)
        self._show_previews()
        self._show_upload()
        self.banners.set_banners(self._banner_items(st, gone))

    def _show_previews(self) -> None:
        images = self.previews.images
        for topic, view in self.palm_views.items():
            if topic in images:
                view.show_rgb(images[topic])
        if self.tracking_view is not None and self.tracking_view.isVisible() and topics.TRACKING_IMAGE in images:
            self.tracking_view.view.show_rgb(images[topics.TRACKING_IMAGE])

    def _show_upload(self) -> None:
        self.upload_panel.show_view(self.client.upload_state())

    def _banner_items(self, st: RecorderStatus, gone: str = "") -> list[tuple[str, str]]:
        if gone:  # alone: everything else shown is the recorder's state when it was last seen
            return [(style.LOST, f"{gone[0].upper()}{gone[1:]}.")]
        items: list[tuple[str, str]] = []
        need = self.client.info.min_free_gb_to_start
        if st.message.startswith("disk low") or st.free_gb < need:
            items.append((style.LOST, f"The disk is almost full ({free_text(st.free_gb)}). Recording cannot go on: "
                                      "upload or copy the episodes off this computer, then start again."))
        for state, colour, what in (("disconnected", style.LOST, "disconnected"), ("stale", style.LOST, "not sending data")):
            names = [style.human_name(d.name) for d in st.devices if d.state == state]
            if names:  # one banner for all of them: several unplugged devices must not fill the screen
                verb = "is" if len(names) == 1 else "are"
                items.append((colour, f"{', '.join(names)} {verb} {what}. Check that it is switched on and its "
                                      "cable is plugged in; it reconnects by itself."))
        problem = self.command_error or (st.message if not st.message.startswith("disk low") else "")
        if problem:
            items.append((style.WARN, f"{problem[0].upper()}{problem[1:]}."))
        if st.recovered:
            items.append((style.IDLE, f"{len(st.recovered)} episode(s) were recovered after the recorder stopped unexpectedly."))
        return items

    def closeEvent(self, event) -> None:
        self.timer.stop()
        self.previews.stop()
        self.runner.shutdown()
        self.client.close()
        self.quit_requested.emit()
        super().closeEvent(event)
