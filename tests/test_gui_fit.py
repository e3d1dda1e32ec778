"""Issue 11, item 4: the window on the rig's screen (800x480 fullscreen, and 1280x800) for every rig
the GUI runs, in the states a collector meets: ready, recording (with the tracking warning),
stopped with a warning, a banner shown, the delete question, the tracking view open, and the
tightest it gets (every sensor DISCONNECTED after a stall, a failed upload). In each: the window
fits its screen, every visible text fits its rectangle (font metrics) and is at least 16 px, no two
visible widgets overlap (banners lie over the content by design), touch targets and dropdown rows
are at least 48 px, and on the bigger screen the content fills it. The rigs' ids are made long, so
every episode id shown is a long one (shortened for display). One window per (rig, screen), walked
through the states."""
from __future__ import annotations

import itertools

import pytest
from PySide6.QtCore import QRect
from PySide6.QtGui import QColor, QFontInfo
from PySide6.QtWidgets import (QAbstractButton, QApplication, QComboBox, QLabel, QMessageBox, QProgressBar, QPushButton,
                               QWidget)

from contract.health import DeviceHealth
from recorder.messages import UploadView
from recorder.tracking_monitor import TrackingState
from tests.conftest import CONFIGS
from tests.test_gui import _commands_done, _gui_on, _redraw, _run_for, _run_until
from ui import style
from ui.card import short_id

RIGS = ["sim-single.yaml", "sim-bimanual.yaml", "sim-stereo.yaml", "sim-robot.yaml"]
SCREENS = [(800, 480), (1280, 800)]
# Where the card is checked with its longest text ("Will be rejected: 0% tracked (left), ..."): it
# needs an episode over the least duration, slow to simulate, so only on the small screen (where it
# is tightest) and not for the stereo rig (its window is the single rig's); elsewhere "too short".
LONGEST_CARD = {"sim-single.yaml", "sim-bimanual.yaml"}
LONG = "-cafeteria-north-wing-02"  # appended to each rig's id: <rig id>-<session start>-<number> is long
TEXT_CLASSES = (QLabel, QAbstractButton, QComboBox)
LEAF_CLASSES = (QLabel, QAbstractButton, QComboBox, QProgressBar)


def _long_id_config(config: str, tmp_path) -> str:
    text = (CONFIGS / config).read_text()
    rig_id = config.removesuffix(".yaml")
    assert f"id: {rig_id}\n" in text
    path = tmp_path / config
    path.write_text(text.replace(f"id: {rig_id}\n", f"id: {rig_id}{LONG}\n"))
    return str(path)  # CONFIGS / an absolute path is that path


def _visible(top: QWidget, classes) -> list[QWidget]:
    return [w for w in top.findChildren(QWidget) if isinstance(w, classes) and w.isVisible() and w.window() is top]


def _rect(w: QWidget, top: QWidget) -> QRect:
    return QRect(w.mapTo(top, w.rect().topLeft()), w.size())


def _px(w: QWidget) -> int:
    return QFontInfo(w.font()).pixelSize()


def _text_fits(w: QWidget) -> tuple[int, int] | None:
    """(needed, available) when `w`'s text does not fit its rectangle; None when it does."""
    fm = w.fontMetrics()
    if isinstance(w, QLabel):
        if w.pixmap() is not None and not w.pixmap().isNull():
            return None
        if w.wordWrap():  # the height it needs for its width
            need = w.heightForWidth(w.width())
            return (need, w.height()) if need > w.height() + 2 else None
        widest = max((fm.horizontalAdvance(line) for line in w.text().split("\n")), default=0)
        lines = max(1, len(w.text().split("\n")))
        if widest > w.contentsRect().width() + 2:
            return widest, w.contentsRect().width()
        return (lines * fm.height(), w.contentsRect().height()) if lines * fm.height() > w.height() else None
    text = w.currentText() if isinstance(w, QComboBox) else w.text()
    room = w.width() - (36 if isinstance(w, QComboBox) else 20)  # the arrow / the sheet's padding and border
    need = fm.horizontalAdvance(text)
    return (need, room) if need > room else None


def _leaves(top: QWidget, exclude: tuple[QWidget, ...]) -> list[QWidget]:
    def excluded(w: QWidget) -> bool:
        return any(w is e or e.isAncestorOf(w) for e in exclude)
    leaves = [w for w in _visible(top, LEAF_CLASSES) if not excluded(w)]
    # A combo's own parts (its line edit, its list) are the combo.
    return [w for w in leaves if not any(isinstance(a, QComboBox) for a in _ancestors(w, top))]


def _ancestors(w: QWidget, top: QWidget) -> list[QWidget]:
    out = []
    p = w.parentWidget()
    while p is not None and p is not top:
        out.append(p)
        p = p.parentWidget()
    return out


def _check_top(top: QWidget, screen: tuple[int, int], state: str, exclude: tuple[QWidget, ...] = ()) -> list[QRect]:
    """The checks every window (main window, tracking view, question) passes; its leaves' rects."""
    where = (state, screen, type(top).__name__)
    hint = top.minimumSizeHint()
    assert hint.width() <= screen[0] and hint.height() <= screen[1], (where, hint)
    assert top.width() <= screen[0] and top.height() <= screen[1], (where, top.size())
    inside = QRect(0, 0, top.width(), top.height())
    leaves = _leaves(top, exclude)
    rects = {w: _rect(w, top) for w in leaves}
    for w in leaves:
        name = f"{type(w).__name__} {getattr(w, 'text', lambda: '')()[:50]!r}"
        assert inside.contains(rects[w]), (where, name, rects[w])
        if isinstance(w, TEXT_CLASSES):
            assert _text_fits(w) is None, (where, name, "needs", _text_fits(w))
            assert _px(w) >= style.FONT_PX, (where, name, _px(w))
        if isinstance(w, (QAbstractButton, QComboBox)):
            assert w.height() >= style.TOUCH_MIN_PX and w.width() >= style.TOUCH_MIN_PX, (where, name, w.size())
    for a, b in itertools.combinations(leaves, 2):
        if a.isAncestorOf(b) or b.isAncestorOf(a):
            continue  # a preview's caption lies on its picture
        assert not rects[a].intersects(rects[b]), (where, "overlap", a.objectName() or a.text()[:30],
                                                   b.objectName() or getattr(b, "text", lambda: "")()[:30],
                                                   rects[a], rects[b])
    return list(rects.values())


def _check(window, screen: tuple[int, int], state: str) -> None:
    _redraw(window.qtbot, window)
    assert (window.width(), window.height()) == screen, (state, window.size())
    rects = _check_top(window, screen, state, exclude=(window.banners,))
    if window.banners.isVisible():  # over the content: the rest of the layout keeps its place
        assert window.banners.parent() is window.centralWidget() and window.banners.y() <= 8, state
    if window.tracking is not None and len(window.tracking.labels) == 2:  # two cube badges do not touch
        top, bottom = sorted((_rect(w, window) for w in window.tracking.labels.values()), key=QRect.top)
        assert bottom.top() - top.bottom() > 4, (state, top, bottom)
    if screen != SCREENS[0]:  # the content spans the bigger screen, and the previews grow into it
        span = QRect()
        for r in rects:
            span = span.united(r)
        assert span.width() >= 0.95 * screen[0] and span.height() >= 0.95 * screen[1], (state, span)
        for view in window.palm_views.values():
            assert view.height() >= 2 * view.minimumHeight(), (state, view.size())


def _check_dropdowns(window, screen) -> None:
    combo = window.collector
    combo.showPopup()
    try:
        view = combo.view()
        window.qtbot.waitUntil(view.isVisible, timeout=5000)
        rows = [view.visualRect(combo.model().index(i, 0)).height() for i in range(combo.count())]
        assert min(rows) >= style.TOUCH_MIN_PX, (screen, rows)
        assert _px(view) >= style.FONT_PX
    finally:
        combo.hidePopup()


def _dominant(button: QPushButton) -> tuple[QColor, QColor]:
    """(fill, text): the commonest colour of the button's inside and the one farthest from it."""
    img = button.grab().toImage()
    counts: dict[int, int] = {}
    for y in range(12, img.height() - 12, 2):
        for x in range(12, img.width() - 12, 2):
            rgb = img.pixel(x, y)
            counts[rgb] = counts.get(rgb, 0) + 1
    fill = QColor(max(counts, key=counts.get))
    text = max((QColor(c) for c in counts), key=lambda c: _distance(c, fill))
    return fill, text


def _distance(a: QColor, b: QColor) -> int:
    return abs(a.red() - b.red()) + abs(a.green() - b.green()) + abs(a.blue() - b.blue())


def _check_disabled_differs(window) -> None:
    """A disabled button reads differently from an enabled one: another fill and a paler text colour,
    as drawn (the sheet's :disabled rule; its italics and dashed edge are not measured here)."""
    enabled, disabled = window.delete_button, window.undo_button
    assert enabled.isEnabled() and not disabled.isEnabled()
    (fill_on, text_on), (fill_off, text_off) = _dominant(enabled), _dominant(disabled)
    assert _distance(fill_on, fill_off) >= 60, (fill_on.name(), fill_off.name())
    assert _distance(text_on, text_off) >= 200, (text_on.name(), text_off.name())
    assert _distance(fill_off, text_off) < _distance(fill_on, text_on)  # paler: less contrast


def _check_tightest(window, screen) -> None:
    """The tightest the window gets: every tile DISCONNECTED after a stall (its longest words, the
    rate line wrapped), the tracking warning, a failed upload (its line and Retry now), from the
    widgets' own update methods (the redraw paused: the simulated sensors are fine, no uploader)."""
    window.timer.stop()
    try:
        for name, tile in window.tiles.tiles.items():
            tile.update_health(DeviceHealth(name, "disconnected", False, 120.0, 118.0, 0.1, 0, "", max_gap_ms=1600.0))
        if window.tracking is not None:
            sides = list(window.tracking.labels)
            window.tracking.update_state(TrackingState({s: False for s in sides}, {}, 0.1, {s: 0.1 for s in sides}, 8.0),
                                         True)
        window.upload_panel.show_view(UploadView("failed", error="no network (the server did not answer)", failed=3,
                                                 retry_in_s=30.0))
        for _ in range(4):  # the layouts take the new texts in (a tile's new height, then the column's)
            QApplication.processEvents()
        assert "gap" in next(iter(window.tiles.tiles.values())).rate_label.text()
        assert window.upload_panel.retry.isVisible()
        _check_top(window, screen, "every sensor DISCONNECTED after a gap, an upload failed", exclude=(window.banners,))
    finally:
        window.timer.start()


@pytest.mark.parametrize("screen", SCREENS, ids=[f"{w}x{h}" for w, h in SCREENS])
@pytest.mark.parametrize("config", RIGS)
def test_the_window_fits_its_screen_in_every_state(qtbot, tmp_path, config, screen):
    with _gui_on(_long_id_config(config, tmp_path), tmp_path, qtbot) as window:
        window.qtbot = qtbot
        # It opens filling its screen (whatever that is here), not at a fixed size in a corner.
        assert window.frameGeometry().size() == window.screen().availableGeometry().size(), window.frameGeometry()
        window.resize(*screen)  # the rig's screen
        _check(window, screen, "ready")
        names = [t.name_label.text() for t in window.tiles.tiles.values()]
        assert len(set(names)) == len(names), names  # each tile a name of its own (their fit: _check)
        captions = {topic: v.caption.text() for topic, v in window.palm_views.items() if v.caption.isVisible()}
        assert captions == {t: style.preview_name(t) for t in window.palm_views}, captions
        _check_dropdowns(window, screen)
        # Every cube hidden from here on: the live warning while recording, then the card says the
        # episode will be rejected for it, and the tracking view what to do (their longest texts).
        cam = next((d for d in window.client.recorder.devices if d.name == "tracking"), None)
        for side in window.client.info.sides if cam is not None else ():
            cam.occlude(side, True)
        window.runner.run("start")
        _run_for(qtbot, window, 0.5)
        _check(window, screen, "recording")
        if cam is not None:
            _run_until(qtbot, window, lambda: "Cube tracked under" in window.tracking.warning.text(), 3.0,
                       "the tracking warning")
            _check(window, screen, "recording, the tracking warning shown")
        long_card = cam is not None and config in LONGEST_CARD and screen == SCREENS[0]
        if long_card:  # over the least duration: rejected for its tracking alone
            _run_for(qtbot, window, 1.7, step=0.25)
        window.runner.run("stop")
        _commands_done(qtbot, window)
        st = window.client.recorder.status()
        episode_id = st.last_episode.episode_id
        card = window.last_label.text()
        assert LONG in episode_id and "Will be rejected" in card and ("tracked" in card or not long_card), card
        assert short_id(episode_id) in card and episode_id not in card
        _check(window, screen, "stopped with a warning")
        _check_disabled_differs(window)
        top = window.start_stop.mapTo(window, window.start_stop.rect().topLeft()).y()
        window.show_notice("Stop first, then delete.")
        _check(window, screen, "banner shown")
        assert window.start_stop.mapTo(window, window.start_stop.rect().topLeft()).y() == top, "the banner pushed the layout"
        window.ask_delete_last()  # the question names the episode by its short id too
        box = window.confirm_box
        qtbot.waitUntil(box.isVisible, timeout=5000)
        assert short_id(episode_id) in box.text() and episode_id not in box.text()
        _check_top(box, screen, "delete question")
        box.done(QMessageBox.No)
        if window.tracking is not None:
            window.show_tracking_view()
            view = window.tracking_view
            # The cubes still hidden: each badge says what to do (its longest text).
            qtbot.waitUntil(lambda: view.size() == window.size()
                            and all("NOT SEEN" in b.text() for b in view.cube_labels.values()), timeout=5000)
            _redraw(qtbot, window)
            _check_top(view, screen, "tracking view")
            assert view.view.width() >= 0.6 * screen[0], "the picture takes the room"
            view.close()
            _check(window, screen, "tracking view closed")
        _check_tightest(window, screen)


def test_tiles_and_previews_have_short_distinct_names():
    bimanual = ["left_palm_thumb", "left_palm_pinky", "left_glove", "right_palm_thumb", "right_palm_pinky",
                "right_glove", "tracking"]
    assert [style.tile_name(n) for n in bimanual] == ["L thumb cam", "L pinky cam", "L glove", "R thumb cam",
                                                      "R pinky cam", "R glove", "Tracking cam"]
    assert style.tile_name("right_robot") == "R robot"
    assert style.tile_name("kitchen_overhead_camera") == "Kitchen ove\u2026"  # cut; the tooltip has it whole
    assert [style.preview_name(f"/{s}/palm/{r}/image") for s in ("left", "right") for r in ("thumb", "pinky")] == \
        ["L thumb", "L pinky", "R thumb", "R pinky"]
