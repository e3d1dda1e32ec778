"""The episode being sent and how fast it goes: for the bar and the rate. Bytes handed to the socket
count here at once; the queue counts only what the server confirmed."""
from __future__ import annotations

import threading
import time
from collections import deque

RATE_WINDOW_S = 10.0  # the rate is the average over this many seconds of sending


class Progress:
    """Written by the uploader's worker thread, read by any (the GUI's status polls). Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._episode = ""
        self._done = 0
        self._samples: deque[tuple[float, int]] = deque(maxlen=64)

    def begin(self, episode_id: str, done: int) -> None:
        """Sending `episode_id` starts (or resumes) with `done` bytes of it already at the server."""
        with self._lock:
            self._episode, self._done = episode_id, done
            self._samples.clear()

    def sent(self, done: int) -> None:
        """`done` bytes of the episode have gone out."""
        with self._lock:
            self._done = done
            self._samples.append((time.monotonic(), done))

    def end(self) -> None:
        with self._lock:
            self._episode = ""

    def view(self) -> tuple[str, int, float]:
        """(episode being sent or "", its bytes gone out, bytes per second over the last seconds)."""
        with self._lock:
            since = time.monotonic() - RATE_WINDOW_S
            s = [x for x in self._samples if x[0] >= since]
            rate = (s[-1][1] - s[0][1]) / (s[-1][0] - s[0][0]) if len(s) >= 2 and s[-1][0] > s[0][0] else 0.0
            return self._episode, self._done, rate
