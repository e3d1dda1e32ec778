"""Where a trigger's action goes: the recorder at once, or the collector's window when one is attached.

The triggers (pedal, clicker, keyboard) live in the recorder process, so they work with no window
at all. Starting and stopping are carried out at once, whoever watches: a window must never add
latency to the pedal, nor lose a stop because it crashed. Deleting the last episode and quitting
are the window's to handle while one is attached (it asks before deleting, and quitting closes
the window, not the recorder under it); with none attached they are done at once, as headless
recording always did.

While the window asks "delete?" every trigger action goes to it, so that the pedal alone answers:
a second delete_last means Yes, a toggle (Page Down) means No, and the pedal never starts an
episode behind an open question. The recorder enters that state itself the moment it hands
delete_last to the window (no press can slip through before the window has drawn the question);
the window ends it (`window_polled(asking=False)`) when the question closes, and a window that
stops polling ends it too.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any, Callable

from recorder.messages import CommandRefused

ATTACHED_S = 1.0  # a window that polled within this long counts as attached (it polls at 10 Hz)
MAX_PENDING = 8  # actions waiting for the window; older ones are dropped (a window that stopped polling)
WINDOW_ACTIONS = ("delete_last", "quit")  # what an attached window handles itself

_IMMEDIATE = ("start", "stop", "toggle")


class TriggerDispatch:
    """`dispatch(action)` is what a TriggerMap calls. `perform(action)` carries an action out on
    the recorder (raising CommandRefused with the reason), `on_quit()` ends a recorder with no
    window, `report(line)` tells what happened. `attached_s=None`: a window is always attached (the
    in-process window of tests and benchmarks)."""

    def __init__(self, perform: Callable[[str], Any], on_quit: Callable[[], None],
                 report: Callable[[str], None] = lambda _: None, *, attached_s: float | None = ATTACHED_S,
                 now: Callable[[], float] = time.monotonic, max_pending: int = MAX_PENDING) -> None:
        self._perform = perform
        self._on_quit = on_quit
        self._report = report
        self._attached_s = attached_s
        self._now = now
        self._lock = threading.Lock()
        self._pending: deque[str] = deque(maxlen=max_pending)
        self._last_poll: float | None = None
        self._asking = False  # the window has a question open: every action is its answer
        self.started = now()  # an idle recorder's grace before its first window counts from here

    def window_polled(self, asking: bool | None = None) -> list[str]:
        """A window looked: mark it attached and hand it the actions queued for it. `asking`: the
        window opened (True) or closed (False) a question; None leaves it as it is."""
        with self._lock:
            if asking is not None:
                self._asking = bool(asking)
            self._last_poll = self._now()
            out = list(self._pending)
            self._pending.clear()
        return out

    def window_attached(self) -> bool:
        if self._attached_s is None:
            return True
        with self._lock:
            return self._last_poll is not None and self._now() - self._last_poll <= self._attached_s

    def unattached_for(self) -> float:
        """Seconds since a window last polled (since this object was made, if none ever did)."""
        with self._lock:
            return self._now() - (self._last_poll if self._last_poll is not None else self.started)

    @property
    def asking(self) -> bool:
        return self._asking

    def dispatch(self, action: str) -> None:
        attached = self.window_attached()
        with self._lock:
            if not attached:
                self._asking = False  # nobody is there to answer
            to_window = attached and (action in WINDOW_ACTIONS or self._asking)
            if to_window:
                self._pending.append(action)
                if action == "delete_last":
                    self._asking = True
        if to_window:
            self._report(f"{action}: passed to the window")
            return
        if action == "quit":
            self._on_quit()
            return
        if action not in _IMMEDIATE + WINDOW_ACTIONS:
            self._report(f"{action} refused: unknown action")
            return
        try:
            result = self._perform(action)
            self._report(f"{action}: {result}")
        except CommandRefused as e:
            self._report(f"{action} refused: {e}")
