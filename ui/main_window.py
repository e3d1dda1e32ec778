"""The collector's window: session, sensors, tracking, recording, delete/undo, previews, upload.

The window is a client of a recorder (recorder/client.py): in the field one in its own process,
reached over its control socket, so closing or crashing the window leaves a recording going.
Everything shown comes from status snapshots, redrawn by a 10 Hz timer; every command and key goes
through CommandRunner and frames through PreviewWorker, so the GUI thread does no device, disk or
socket I/O and never waits for any.
"""
from __future__ import annotations

import json

from PySide6.QtCore import QEvent, QObject, Qt, QTimer, Signal
from PySide6.QtGui import QKeyEvent
from PySide6.QtWidgets import (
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
from recorder.messages import RecorderStatus
from recorder.recorder import Recorder
from ui import style
from ui.card import KEY_WORDS, card, delete_words, short_id
from ui.banner_items import banner_items
from ui.commands import CommandRunner
from ui.previews import PreviewWorker
from ui.questions import DISCARD, STOP_AND_SAVE, close_question, delete_question
from ui.tracking_view import TrackingViewDialog
from ui.session_combo import GuiSettings, SessionCombo, entry_problem, load_last_session
from ui.upload_panel import UploadPanel
from ui.sensor_grid import SensorColumn
from ui.widgets import Banners, ImageView, RecordingIndicator, Thumbnails

REFRESH_MS = 100
NOTICE_S = 4.0  # a passing notice ("Stop first, then delete.") goes away by itself after this long
_QT_KEYS = {
    Qt.Key_PageDown: "page_down", Qt.Key_PageUp: "page_up", Qt.Key_Space: "space", Qt.Key_Return: "enter",
    Qt.Key_Enter: "enter", Qt.Key_Escape: "esc", Qt.Key_Tab: "tab", Qt.Key_Up: "up", Qt.Key_Down: "down",
    Qt.Key_Left: "left", Qt.Key_Right: "right", Qt.Key_Home: "home", Qt.Key_End: "end",
    Qt.Key_MediaPlay: "media_play_pause", Qt.Key_MediaNext: "media_next", Qt.Key_MediaPrevious: "media_previous",
}
_IGNORED_IN_QUESTION = ("enter", "space")  # a keyboard's Enter or Space must not answer the delete question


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
        self.previews = PreviewWorker(client, self.palm_rotations, sides=tuple(info.sides))
        self.deleted: list[str] = []  # episodes this window moved to the trash, newest last (undo)
        self.just_deleted = ""  # the card says "Deleted ..." until the next episode starts
        self.notice = ""  # a passing notice, cleared by notice_timer
        self.notice_timer = QTimer(self)
        self.notice_timer.setSingleShot(True)
        self.notice_timer.timeout.connect(self._clear_notice)
        self.command_error = ""
        self.confirm_box: QMessageBox | None = None
        self.close_box: QMessageBox | None = None  # "close while recording?"
        self._close_now = False  # closing without asking (the recorder ended, the app quits)
        self.tracking_view: TrackingViewDialog | None = None
        self.last_status: RecorderStatus | None = None
        self.setWindowTitle(f"DexWild recorder: {info.rig_id}")
        self.setStyleSheet(style.SHEET)
        # The whole screen, whatever its size (800x480 on the rig, 1280x800 on a bigger one): the
        # layout grows into it; maximized where a window manager runs, screen-sized where none does.
        self.resize(self.screen().availableGeometry().size())
        self.setWindowState(Qt.WindowMaximized)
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
    def _combo(self, what: str, items: list[str]) -> SessionCombo:
        c = SessionCombo(what, items)
        c.chosen.connect(self._session_changed)
        c.view().installEventFilter(self)  # an open list takes the keys: the pedal's must still work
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
        # Banners lie over the top of the window (not in the layout): a problem shown must not push
        # the buttons off an 800x480 screen.
        self.banners = Banners(root)

        session = QHBoxLayout()
        self.collector = self._combo("collector", s.collectors)
        self.location = self._combo("location", s.locations)
        self.task = self._combo("task", s.tasks)
        for combo, tip in ((self.collector, "Collector"), (self.location, "Location"), (self.task, "Task")):
            combo.setToolTip(tip)
            session.addWidget(combo, 1)
        self.counter = QLabel()
        self.counter.setStyleSheet("font-weight: bold;")
        session.addWidget(self.counter)
        outer.addLayout(session)

        # Two columns: what the collector does and reads (left), what the sensors say (right). On a
        # bigger screen both grow: the previews take the left's extra height, the tiles the width.
        body = QHBoxLayout()
        body.addLayout(self._controls(), 4)
        info = self.client.info
        self.sensors = SensorColumn(list(info.devices), list(info.sides), info.has_tracking)
        self.sensors.tracking_view_asked.connect(self.show_tracking_view)
        self.tiles, self.tracking = self.sensors.tiles, self.sensors.tracking
        body.addWidget(self.sensors, 5)
        outer.addLayout(body, 1)
        self.setCentralWidget(root)

    def _controls(self) -> QVBoxLayout:
        left = QVBoxLayout()
        top = QHBoxLayout()  # the REC bar beside START/STOP: one row, not two, on a 480-pixel screen
        self.indicator = RecordingIndicator()
        self.indicator.setMinimumHeight(style.START_PX)
        top.addWidget(self.indicator, 3)
        self.start_stop = self._button("START", lambda: self.runner.run("toggle"))
        self.start_stop.setObjectName("startStop")
        top.addWidget(self.start_stop, 2)
        left.addLayout(top)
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
        least = (80, 60) if len(self.palm_rotations) > 2 else (128, 96)  # one row fits an 800x480 screen
        for topic in self.palm_rotations:  # a hand's thumb and pinky cameras side by side, left hand first
            self.palm_views[topic] = ImageView(*least, style.preview_name(topic))
        left.addWidget(Thumbnails(list(self.palm_views.values())), 1)  # takes a bigger screen's height
        self.upload_label = self.upload_panel.line
        left.addWidget(self.upload_panel)
        return left

    def _combos(self) -> tuple[SessionCombo, ...]:
        return tuple(c for c in (getattr(self, "collector", None), getattr(self, "location", None),
                                 getattr(self, "task", None)) if c is not None)

    def _apply_last_session(self) -> None:
        last = load_last_session(self.settings.session_file)
        for combo, key in ((self.collector, "collector"), (self.location, "location"), (self.task, "task")):
            value = last.get(key)  # a name typed on screen last time is offered again
            if isinstance(value, str) and entry_problem(value, combo.entries(), key) is None:
                combo.set_entry(value)
        self._session_changed()

    def _take_recorder_session(self, st: RecorderStatus) -> None:
        """Show the recorder's collector, location and task (added to a list that lacks them)."""
        for combo, value in ((self.collector, st.collector), (self.location, st.location), (self.task, st.task)):
            combo.set_entry(value)

    # ---- commands ----------------------------------------------------------------------------
    def _window_action(self, action: str) -> None:
        """A trigger action the recorder left for the window (see recorder/trigger_dispatch.py):
        while the delete question is open, delete_last answers Yes and any other action No."""
        box = self.confirm_box
        if box is not None:
            if action == "delete_last":
                box.done(QMessageBox.Yes)
            elif action != "quit":
                box.done(QMessageBox.No)
                return
        if action == "quit":
            self.close()
        elif action == "delete_last":
            if box is None:
                self.ask_delete_last()
        else:  # held for the window while it asked (the question closed meanwhile): done now
            self.runner.run(action)

    def show_notice(self, text: str) -> None:
        """A notice that goes away by itself (not a banner that stays until something succeeds)."""
        self.notice = text
        self.notice_timer.start(int(NOTICE_S * 1000))
        self.refresh()

    def _clear_notice(self) -> None:
        self.notice = ""
        self.refresh()

    def eventFilter(self, obj: QObject, event: QEvent) -> bool:
        """The delete question's keys: Enter and Space do nothing there (a keyboard's Enter would
        answer without the collector meaning it); the other trigger keys are the pedal's, handled
        as the recorder dispatches them (delete again: Yes; start/stop: No)."""
        if event.type() == QEvent.KeyPress and obj in [c.view() for c in self._combos()]:
            name = self._key_name(event)
            if name is not None and name in self.trigger_keys:
                for c in self._combos():
                    c.hidePopup()  # the choice stays what it was; the pedal does what it always does
                self.runner.press(name)
                return True
        if obj is self.tracking_view and event.type() == QEvent.KeyPress:
            name = self._key_name(event)
            if name is not None and name in self.trigger_keys:  # the view has the focus once opened
                self.runner.press(name)
                return True
        if obj is self.confirm_box and event.type() == QEvent.KeyPress:
            if event.key() in (Qt.Key_Return, Qt.Key_Enter, Qt.Key_Space):
                return True
            name = self._key_name(event)
            if name is not None and name in self.trigger_keys:
                self.runner.press(name)
                return True
        return super().eventFilter(obj, event)

    @staticmethod
    def _key_name(event: QKeyEvent) -> str | None:
        return _QT_KEYS.get(event.key()) or (event.text().lower() if event.text().isprintable() and event.text() else None)

    def keyPressEvent(self, event: QKeyEvent) -> None:
        name = self._key_name(event)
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

    def _key_words(self, action: str, fallback: str) -> str:
        """The key to name for `action` in the delete question: the pedal's, never Enter or Space,
        which the question ignores."""
        key = next((k for k, a in self.trigger_keys.items() if a == action and k not in _IGNORED_IN_QUESTION), None)
        return KEY_WORDS.get(key, key.upper()) if key else fallback

    def ask_delete_last(self) -> None:
        st = self.client.status()
        if st.state == "recording":
            self.client.set_asking(False)
            self.show_notice("Stop first, then delete.")
            return
        if st.deletable is None:
            self.client.set_asking(False)
            self.show_notice(f"Nothing to delete at {st.location}.")
            return
        last = st.last_episode
        length = f" ({last.duration_s:.1f} s)" if last and last.episode_id == st.deletable else ""
        # The pedal answers: its delete key again is Yes, its start/stop key is No (TriggerDispatch
        # hands both to the window while it asks).
        box = delete_question(self, st.deletable, length, self._key_words("delete_last", "tap"),
                              self._key_words("toggle", "tap"))
        box.installEventFilter(self)
        episode_id = st.deletable
        box.finished.connect(lambda result: self._delete_answered(result, episode_id))
        self.confirm_box = box
        self.client.set_asking(True)
        box.open()  # not exec(): the window keeps redrawing while the question is open

    def _delete_answered(self, result: int, episode_id: str) -> None:
        self.confirm_box = None
        self.client.set_asking(False)
        if result == QMessageBox.Yes and self.client.status().deletable == episode_id:
            self.runner.run("delete_last")
        elif result != QMessageBox.Yes:
            self.show_notice(f"Not deleted: {short_id(episode_id)} is kept.")

    def undo_delete(self) -> None:
        if self.deleted:
            self.runner.run("restore", {"episode_id": self.deleted[-1]})

    def show_tracking_view(self) -> None:
        if self.tracking_view is None:
            self.tracking_view = TrackingViewDialog(self, tuple(self.client.info.sides))
            self.tracking_view.finished.connect(self._tracking_view_closed)
            self.tracking_view.installEventFilter(self)  # the pedal works with the view open and focused
        self.previews.tracking_enabled = True
        self.tracking_view.show_over(self)

    def _tracking_view_closed(self, *_: object) -> None:
        self.previews.tracking_enabled = False

    def _command_done(self, action: str, ok: bool, text: str) -> None:
        if ok and action == "key" and not text:
            pass  # a key the recorder debounced: nothing happened, nothing to clear
        elif ok and action == "close":
            self.close_now()
            return
        elif ok:
            self.command_error = ""
            if action == "delete_last":
                self.deleted.append(text)
                self.just_deleted = text
            elif action == "restore" and text in self.deleted:
                self.deleted.remove(text)
                self.just_deleted = ""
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
        # Only episodes the verdict keeps count toward the target; the others are said beside it.
        failing = st.count_at_location - st.passed_at_location
        self.counter.setText(f"{st.passed_at_location} / {st.episodes_target} at {st.location}"
                             + (f" (+{failing} to delete)" if failing > 0 else ""))
        if recording:
            self.just_deleted = ""
        text, colour = card(st.last_episode, delete_words(self.trigger_keys), self.just_deleted)
        if text != self.last_label.text():
            self.last_label.setText(text)
        sheet = f"color: {colour};" + (" font-weight: bold;" if colour == style.LOST else "")
        if sheet != self.last_label.styleSheet():  # a new sheet re-polishes the widget: only on change
            self.last_label.setStyleSheet(sheet)
        self.sensors.update_state(st, recording)
        self._show_previews()
        self._show_upload()
        self.banners.set_banners(self._banner_items(st, gone))
        self._place_banners()

    def _place_banners(self) -> None:
        self.banners.place_over(self.centralWidget())

    def resizeEvent(self, event) -> None:
        super().resizeEvent(event)
        self._place_banners()

    def _show_previews(self) -> None:
        images = self.previews.images
        for topic, view in self.palm_views.items():
            if topic in images:
                view.show_rgb(images[topic])
        view = self.tracking_view
        if view is not None and view.isVisible():
            st = self.last_status
            view.indicator.show_state(st is not None and st.state == "recording", st.elapsed_s if st else 0.0)
            if topics.TRACKING_IMAGE in images:
                view.view.show_rgb(images[topics.TRACKING_IMAGE])
                view.show_cubes(self.previews.cubes)

    def _show_upload(self) -> None:
        self.upload_panel.show_view(self.client.upload_state())

    def _banner_items(self, st: RecorderStatus, gone: str = "") -> list[tuple[str, str]]:
        return banner_items(st, self.client.info.min_free_gb_to_start, gone, self.notice, self.command_error)

    def close_now(self) -> None:
        """Close without asking (the recorder quit, or the program ends): a recording goes on."""
        self._close_now = True
        self.close()

    def _ask_close(self, episode_id: str) -> None:
        if self.close_box is not None:
            return
        box = close_question(self, episode_id)
        box.finished.connect(lambda code: self._close_answered(code, episode_id))
        self.close_box = box
        box.open()

    def _close_answered(self, code: int, episode_id: str) -> None:
        self.close_box = None
        if code not in (STOP_AND_SAVE, DISCARD):
            return  # keep recording: nothing changes, the window stays

        def stop_then() -> str:
            stopped = str(self.client.perform("stop"))
            if code == DISCARD and self.client.status().deletable == stopped == episode_id:
                self.client.perform("delete_last")  # to the trash: `dexwild episodes restore` brings it back
                return f"discarded {stopped}"
            return f"saved {stopped}"

        self.runner.call("close", stop_then)

    def closeEvent(self, event) -> None:
        st = self.last_status
        if not self._close_now and st is not None and st.state == "recording" and not self.client.problem():
            event.ignore()  # the recorder would go on recording with nobody watching: ask
            self._ask_close(st.episode_id or "")
            return
        self.timer.stop()
        self.notice_timer.stop()
        self.previews.stop()
        self.runner.shutdown()
        self.client.close()
        self.quit_requested.emit()
        super().closeEvent(event)
