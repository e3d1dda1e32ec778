"""The collector, location and task pickers: a list from the rig config plus "Add a name…", so a
collector whose name is not listed (a new site, a new task) is not stuck. A typed entry is checked
as the rig config's lists are (app/config.py SessionChoices: not empty, no duplicate) and as the
episode record's labels are (contract/names.py check_label: printable, length-capped). Also the
window's settings (GuiSettings) and the remembered last choice."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import QComboBox, QInputDialog, QLineEdit, QStyledItemDelegate, QWidget

from contract.names import UnsafeName, check_label

ADD_ROW = "Add a name\u2026"


def entry_problem(text: str, existing: list[str], what: str) -> str | None:
    """Why `text` cannot be a new entry, in one line; None when it can (or names one listed)."""
    name = text.strip()
    if not name:
        return f"a {what} name cannot be empty"
    try:
        check_label(name, f"the {what} name")
    except UnsafeName as e:
        return str(e)
    return None


class SessionCombo(QComboBox):
    """`chosen(text)` when a listed entry is picked or a new one is added; the add row itself is
    never the choice (picking it asks for the name, cancelling goes back to the previous entry)."""

    chosen = Signal(str)

    def __init__(self, what: str, items: list[str], parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.what = what
        self.addItems(items)
        self.addItem(ADD_ROW)
        self.setSizeAdjustPolicy(QComboBox.AdjustToMinimumContentsLengthWithIcon)
        self.setMinimumContentsLength(6)
        self.setFocusPolicy(Qt.NoFocus)  # keys belong to the clicker/pedal, not to widgets
        # The styled delegate heeds the style sheet's item min-height (touch-sized rows); the
        # combo's default menu delegate draws 27 px rows whatever the sheet says.
        self.setItemDelegate(QStyledItemDelegate(self))
        self._current = self.currentText()
        self.dialog: QInputDialog | None = None  # the open "new name" question (tests answer it)
        self.currentIndexChanged.connect(self._changed)

    def entries(self) -> list[str]:
        return [self.itemText(i) for i in range(self.count() - 1)]

    def set_entry(self, value: str) -> None:
        """Show `value` (added to the list when missing) without emitting `chosen`."""
        self.blockSignals(True)
        if value not in self.entries():
            self.insertItem(self.count() - 1, value)
        self.setCurrentText(value)
        self._current = value
        self.blockSignals(False)

    def _changed(self, index: int) -> None:
        if index == self.count() - 1 and self.count() > 1:
            self._ask("")
            return
        self._current = self.currentText()
        self.chosen.emit(self._current)

    def _ask(self, problem: str) -> None:
        dialog = QInputDialog(self.window())
        dialog.setWindowTitle(f"New {self.what}")
        dialog.setLabelText((f"{problem[0].upper()}{problem[1:]}.\n" if problem else "") + f"Type the {self.what}'s name:")
        dialog.setTextEchoMode(QLineEdit.Normal)
        dialog.textValueSelected.connect(self._typed)
        dialog.rejected.connect(self._back)
        self.dialog = dialog
        dialog.open()  # not exec(): the window keeps redrawing and the pedal keeps working

    def _back(self) -> None:
        self.dialog = None
        self.blockSignals(True)
        self.setCurrentText(self._current)
        self.blockSignals(False)

    def _typed(self, text: str) -> None:
        self.dialog = None
        problem = entry_problem(text, self.entries(), self.what)
        if problem:
            self._back()
            self._ask(problem)
            return
        name = text.strip()
        same = next((e for e in self.entries() if e.casefold() == name.casefold()), None)
        self.set_entry(same or name)  # a listed name typed again is picked, not added twice
        self.chosen.emit(self._current)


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
