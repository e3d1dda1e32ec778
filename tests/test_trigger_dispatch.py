"""Where a trigger's action goes (recorder/trigger_dispatch.py): start/stop at once whoever watches,
delete-last and quit to an attached window, and at once with none. Time is a hand-moved number, so
"attached" is exact; the last test drives a real recorder through a real TriggerMap."""
from __future__ import annotations

import pytest

from app.config import load_rig_config
from recorder.control import perform
from recorder.messages import CommandRefused
from recorder.timed import wait_until_ready
from recorder.trigger_dispatch import ATTACHED_S, TriggerDispatch
from recorder.triggers import TriggerMap
from tests.conftest import CONFIGS
from tests.helpers import virtual_recorder


class Rig:
    """What a dispatch calls, written down: performed actions, quits, reported lines; a clock."""

    def __init__(self, refuse: str = "") -> None:
        self.t = 100.0
        self.performed: list[str] = []
        self.quits = 0
        self.lines: list[str] = []
        self.refuse = refuse

    def perform(self, action: str) -> str:
        if action == self.refuse:
            raise CommandRefused("no episode recorded in this session to delete")
        self.performed.append(action)
        return f"did {action}"

    def quit(self) -> None:
        self.quits += 1

    def dispatch(self, **kw) -> TriggerDispatch:
        return TriggerDispatch(self.perform, self.quit, self.lines.append, now=lambda: self.t, **kw)


def test_start_stop_and_toggle_are_performed_at_once_whether_or_not_a_window_is_attached():
    rig = Rig()
    d = rig.dispatch()
    d.dispatch("toggle")  # no window ever polled
    d.window_polled()
    d.dispatch("start")
    d.dispatch("stop")
    assert rig.performed == ["toggle", "start", "stop"]
    assert d.window_polled() == [] and rig.lines == ["toggle: did toggle", "start: did start", "stop: did stop"]


def test_delete_last_goes_to_an_attached_window_once_and_is_done_at_once_without_one():
    rig = Rig()
    d = rig.dispatch()
    d.dispatch("delete_last")  # no window: today's headless behaviour
    assert rig.performed == ["delete_last"]
    d.window_polled()
    rig.t += ATTACHED_S  # polled just this long ago: still attached
    d.dispatch("delete_last")
    assert rig.performed == ["delete_last"], "not performed: the window asks first"
    assert d.window_polled() == ["delete_last"]
    assert d.window_polled() == [], "handed over once"
    rig.t += ATTACHED_S + 0.01  # the window stopped polling (crashed)
    d.dispatch("delete_last")
    assert rig.performed == ["delete_last", "delete_last"]


def test_quit_closes_an_attached_window_and_ends_a_recorder_without_one():
    rig = Rig()
    d = rig.dispatch()
    d.window_polled()
    d.dispatch("quit")
    assert rig.quits == 0 and d.window_polled() == ["quit"]
    rig.t += 5.0
    d.dispatch("quit")
    assert rig.quits == 1 and d.window_polled() == []


def test_a_refusal_is_reported_not_raised_and_an_unknown_action_is_refused():
    rig = Rig(refuse="delete_last")
    d = rig.dispatch()
    d.dispatch("delete_last")
    d.dispatch("fly")
    assert rig.lines == ["delete_last refused: no episode recorded in this session to delete", "fly refused: unknown action"]
    assert rig.performed == []


def test_the_queue_for_a_window_is_bounded_and_keeps_the_newest():
    rig = Rig()
    d = rig.dispatch(max_pending=3)
    d.window_polled()
    for action in ["delete_last", "quit", "delete_last", "quit"]:
        d.dispatch(action)
    assert d.window_polled() == ["quit", "delete_last", "quit"]


def test_unattached_time_counts_from_creation_then_from_the_last_poll():
    rig = Rig()
    d = rig.dispatch()
    rig.t += 3.0
    assert d.unattached_for() == pytest.approx(3.0) and not d.window_attached()
    d.window_polled()
    rig.t += 0.5
    assert d.unattached_for() == pytest.approx(0.5) and d.window_attached()


def test_an_in_process_window_is_always_attached():
    rig = Rig()
    d = rig.dispatch(attached_s=None)
    rig.t += 1000.0  # never polled
    d.dispatch("delete_last")
    assert rig.performed == [] and d.window_polled() == ["delete_last"]


def test_a_pedal_press_through_the_trigger_map_starts_and_stops_a_real_recorder(tmp_path):
    rig = load_rig_config(CONFIGS / "sim-single.yaml", tmp_path / "data")
    with virtual_recorder(rig) as rec:
        assert wait_until_ready(rec)
        lines: list[str] = []
        d = TriggerDispatch(lambda a: perform(rec, a), lambda: None, lines.append)
        keys = TriggerMap({"page_down": "toggle", "page_up": "delete_last"}, 0.3, d.dispatch, rec.clock.mono_ns)
        assert keys.press("page_down") == "toggle"
        assert rec.status().state == "recording"
        assert keys.press("page_down") is None, "a bounce within the debounce time"
        rec.clock.sleep(1.0)
        keys.press("page_down")
        assert rec.status().state == "idle" and rec.status().last_episode is not None
        episode = rec.status().deletable
        d.window_polled()
        keys.press("page_up")  # a window polled just now (no virtual time passes for the monotonic clock)
        assert rec.status().deletable == episode and d.window_polled() == ["delete_last"]
    assert lines[0].startswith("toggle: started ") and lines[1].startswith("toggle: stopped ")


def test_while_the_window_asks_every_action_is_its_answer_until_it_closes_the_question():
    rig = Rig()
    d = rig.dispatch()
    d.window_polled()
    d.dispatch("delete_last")  # handed to the window, which will ask: from now on it answers
    assert d.asking
    d.dispatch("toggle")  # Page Down = No: must not start an episode behind the question
    assert rig.performed == [] and d.window_polled() == ["delete_last", "toggle"]
    d.window_polled(asking=False)  # the question closed
    d.dispatch("toggle")
    assert rig.performed == ["toggle"]
    d.window_polled(asking=True)  # a question opened by touch (the Delete last button)
    d.dispatch("stop")
    assert rig.performed == ["toggle"] and d.window_polled() == ["stop"]
    rig.t += ATTACHED_S + 0.1  # the window went away with its question open: nobody answers
    d.dispatch("toggle")
    assert rig.performed == ["toggle", "toggle"] and not d.asking


def test_the_window_asking_travels_on_gui_poll(tmp_path):
    from recorder.window_commands import WindowLink, window_answer

    rig = Rig()
    d = rig.dispatch()
    with virtual_recorder(load_rig_config(CONFIGS / "sim-single.yaml", tmp_path / "d")) as rec:
        link = WindowLink(on_poll=d.window_polled)
        window_answer(rec, link, "gui_poll", {"asking": True})
        assert d.asking
        window_answer(rec, link, "gui_poll", {})
        assert d.asking, "a poll that says nothing leaves it"
        window_answer(rec, link, "gui_poll", {"asking": False})
        assert not d.asking
        with pytest.raises(TypeError, match="asking must be"):
            window_answer(rec, link, "gui_poll", {"asking": "yes"})
