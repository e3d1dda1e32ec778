"""The window's questions: delete the last episode (answered by the pedal, see TriggerDispatch) and
close while recording. Non-modal (`open()`, not `exec()`): the window keeps redrawing meanwhile.
Buttons are touch-sized, take no key focus and none is the default, so Enter answers nothing."""
from __future__ import annotations

from PySide6.QtCore import Qt
from PySide6.QtWidgets import QMessageBox, QPushButton, QWidget

from ui import style
from ui.card import short_id

# What the close question's answers return (QMessageBox.done codes of our own).
STOP_AND_SAVE, KEEP_RECORDING, DISCARD = 101, 102, 103


def _button(box: QMessageBox, text: str, role: QMessageBox.ButtonRole, code: int) -> QPushButton:
    b = box.addButton(text, role)
    b.setFocusPolicy(Qt.NoFocus)
    b.setMinimumHeight(style.TOUCH_PX)
    b.clicked.connect(lambda: box.done(code))
    return b


def delete_question(parent: QWidget, episode_id: str, length: str, yes_key: str, no_key: str) -> QMessageBox:
    """Yes/No, named with the pedal keys that answer them; `box.yes_button`, `box.no_button`."""
    box = QMessageBox(QMessageBox.Warning, "Delete last episode",
                      f"Delete episode {short_id(episode_id)}{length}?\nIt goes to the trash and can be "
                      "restored (Undo delete).", QMessageBox.NoButton, parent)
    box.yes_button = _button(box, f"Yes, delete ({yes_key})", QMessageBox.YesRole, QMessageBox.Yes)
    box.no_button = _button(box, f"No, keep it ({no_key})", QMessageBox.NoRole, QMessageBox.No)
    box.setEscapeButton(box.no_button)
    return box


def close_question(parent: QWidget, episode_id: str) -> QMessageBox:
    """Closing while recording: the recorder runs on without the window, so say what becomes of
    the episode. `box.buttons_by_code` maps STOP_AND_SAVE, KEEP_RECORDING, DISCARD to buttons."""
    box = QMessageBox(QMessageBox.Question, "Recording",
                      f"Episode {short_id(episode_id)} is recording.\nClose the window and…",
                      QMessageBox.NoButton, parent)
    box.buttons_by_code = {
        STOP_AND_SAVE: _button(box, "Stop and save", QMessageBox.AcceptRole, STOP_AND_SAVE),
        KEEP_RECORDING: _button(box, "Keep recording", QMessageBox.RejectRole, KEEP_RECORDING),
        DISCARD: _button(box, "Discard (to the trash)", QMessageBox.DestructiveRole, DISCARD),
    }
    box.setEscapeButton(box.buttons_by_code[KEEP_RECORDING])
    return box
