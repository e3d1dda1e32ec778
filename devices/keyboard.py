"""Keyboard triggers (a presenter clicker or foot pedal is a USB keyboard) through pynput."""
from __future__ import annotations

from typing import Any, Callable


def key_name(key: Any) -> str:
    """pynput key -> the name used in the rig config: 'page_down', 'space', or the character."""
    char = getattr(key, "char", None)
    if char:
        return char
    name = getattr(key, "name", None)
    return name if name else str(key)


class KeyboardTrigger:
    """Calls `on_key(name)` for every key press; owns the pynput listener thread."""

    def __init__(self, on_key: Callable[[str], None]) -> None:
        self._on_key = on_key
        self._listener = None

    def start(self) -> None:
        from pynput import keyboard  # imported here: it needs a display (X) to load

        self._listener = keyboard.Listener(on_press=lambda k: self._on_key(key_name(k)))
        self._listener.start()
        self._listener.wait()

    def stop(self) -> None:
        if self._listener is None:
            return
        self._listener.stop()
        self._listener.join(0.3)
        if self._listener.is_alive():
            # On Xorg the listener only notices stop() at the next input event (pynput issue #583):
            # a shift tap, which no application acts on, wakes it.
            from pynput.keyboard import Controller, Key

            Controller().tap(Key.shift)
            self._listener.join(2.0)
        self._listener = None
