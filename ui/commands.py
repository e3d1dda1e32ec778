"""Runs recorder commands off the GUI thread and reports back through a Qt signal.

Starting or stopping an episode waits for the recorder's writer thread (file creation, fsync), and
a recorder in another process is a socket away; the GUI thread must never wait for either, so
every command goes through one worker thread, in order.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

from PySide6.QtCore import QObject, Signal

from recorder.client import RecorderClient
from recorder.messages import CommandRefused


class CommandRunner(QObject):
    # action, ok, result text or refusal reason (delivered on the GUI thread: queued connection)
    done = Signal(str, bool, str)

    def __init__(self, client: RecorderClient, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self._client = client
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="gui-commands")

    def run(self, action: str, args: dict[str, Any] | None = None) -> None:
        self._pool.submit(self._call, action, lambda: self._client.perform(action, args or {}))

    def press(self, key: str) -> None:
        """A trigger key pressed in the window: debounced and dispatched by the recorder, like the pedal."""
        self._pool.submit(self._call, "key", lambda: self._client.press(key))

    def call(self, label: str, fn: Callable[[], Any]) -> None:
        """Run any blocking call (e.g. saving the session choice) on the worker."""
        self._pool.submit(self._call, label, fn)

    def _call(self, label: str, fn: Callable[[], Any]) -> None:
        try:
            result = fn()
            self.done.emit(label, True, "" if result is None else str(result))
        except CommandRefused as e:
            self.done.emit(label, False, str(e))
        except Exception as e:  # the GUI shows it as a banner; it must never crash the window
            self.done.emit(label, False, f"{type(e).__name__}: {e}")

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True)
