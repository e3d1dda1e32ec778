"""When the uploader may send again after a network or server error: exponential backoff with
"equal jitter" (base * 2^(n-1), capped, times a random factor in [0.5, 1]), so a fleet of devices
coming back from the same outage spreads out. One for all requests: on a dead Wi-Fi every episode
would fail the same way."""
from __future__ import annotations

import random
import threading
import time


class Backoff:
    """Thread-safe: the worker thread fails and succeeds, any thread reads or clears."""

    def __init__(self, base_s: float, max_s: float) -> None:
        self.base_s, self.max_s = base_s, max_s
        self._lock = threading.Lock()
        self._failures = 0  # in a row
        self._resume_at = 0.0  # monotonic time before which no request goes out

    def failed(self, retry_after_s: float | None = None) -> float:
        """One more error in a row; the delay before the next request (at least what the server asked)."""
        with self._lock:
            self._failures += 1
            cap = min(self.max_s, self.base_s * 2 ** min(self._failures - 1, 30))
            delay = max(cap * random.uniform(0.5, 1.0), retry_after_s or 0.0)
            self._resume_at = time.monotonic() + delay
            return delay

    def succeeded(self) -> None:
        with self._lock:
            self._failures = 0

    def clear(self) -> None:
        """Retry now: no wait, and the next error starts from the base again."""
        with self._lock:
            self._failures, self._resume_at = 0, 0.0

    def wait_s(self) -> float:
        """Seconds left before a request may go out (0: now)."""
        with self._lock:
            return max(0.0, self._resume_at - time.monotonic())
