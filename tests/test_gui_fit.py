"""Issue 11, item 4 (first part): the window on the rig's 800x480 screen in the states a collector
meets: it fits, text fits its rectangle (font metrics), visible widgets do not overlap, banners lie
over the content instead of pushing it off screen, and touch targets are at least 48 px."""
from __future__ import annotations

import pytest
from PySide6.QtCore import QRect
from PySide6.QtWidgets import QComboBox, QLabel, QPushButton, QWidget

from tests.test_gui import _commands_done, _gui_on, _redraw, _run_for
from ui import style

SCREEN = (800, 480)


def _visible(window, cls) -> list[QWidget]:
    return [w for w in window.findChildren(cls) if w.isVisible() and w.window() is window]


def _rect(w: QWidget, window) -> QRect:
    return QRect(w.mapTo(window, w.rect().topLeft()), w.size())


def _check(window, state: str) -> None:
    window.resize(*SCREEN)
    _redraw(window.qtbot, window)
    hint = window.minimumSizeHint()
    assert hint.width() <= SCREEN[0] and hint.height() <= SCREEN[1], (state, hint)
    screen = QRect(0, 0, *SCREEN)
    for b in _visible(window, QPushButton) + _visible(window, QComboBox):
        assert b.height() >= style.TOUCH_MIN_PX, (state, b.text() if hasattr(b, "text") else b, b.height())
    for w in _visible(window, QLabel) + _visible(window, QPushButton) + _visible(window, QComboBox):
        assert screen.contains(_rect(w, window)), (state, type(w).__name__, _rect(w, window))
    # Labels: their text fits (word-wrapped ones: the height they need for their width).
    for label in _visible(window, QLabel):
        if label.pixmap() is not None and not label.pixmap().isNull():
            continue
        need = label.heightForWidth(label.width()) if label.wordWrap() else label.sizeHint().height()
        if label.wordWrap():
            assert need <= label.height() + 2, (state, label.text()[:60], need, label.height())
        else:
            fm = label.fontMetrics()
            widest = max((fm.horizontalAdvance(line) for line in label.text().split("\n")), default=0)
            assert widest <= label.contentsRect().width() + 2, (state, label.text()[:60], widest, label.width())
    # Banners lie over the content: the rest of the layout keeps its place.
    if window.banners.isVisible():
        assert window.banners.parent() is window.centralWidget() and window.banners.y() <= 8


# The bimanual rig is not here yet: its seven tiles in four columns leave 79 px for "120 / 120 Hz"
# (91 px), and tile text is 10 pt; the tile grid needs the redesign of issue 11, item 4.
@pytest.mark.parametrize("config", ["sim-single.yaml"])
def test_the_window_fits_800x480_in_every_state(qtbot, tmp_path, config):
    with _gui_on(config, tmp_path, qtbot) as window:
        window.qtbot = qtbot
        _check(window, "ready")
        window.runner.run("start")
        _run_for(qtbot, window, 0.5)
        _check(window, "recording")
        window.runner.run("stop")
        _commands_done(qtbot, window)
        assert "Will be rejected" in window.last_label.text()
        _check(window, "stopped with a warning")
        window.show_notice("Stop first, then delete.")
        top = window.start_stop.mapTo(window, window.start_stop.rect().topLeft()).y()
        _check(window, "banner shown")
        assert window.start_stop.mapTo(window, window.start_stop.rect().topLeft()).y() == top, "the banner pushed the layout"
