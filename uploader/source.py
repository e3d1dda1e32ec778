"""The bytes of one upload and the pace they may go at: Source (a file read piece by piece by
position, never whole, or a small bytes object) and TokenBucket (the optional bandwidth limit)."""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path

from uploader.errors import REFUSED, TusError

__all__ = ["PIECE", "Source", "TokenBucket"]

PIECE = 256 * 1024  # what is read from the file and handed to the socket at once


class TokenBucket:
    """At most `rate` bytes per second on average, bursts of at most `burst` bytes. Thread-safe."""

    def __init__(self, rate: float, burst: float | None = None) -> None:
        if not rate > 0:
            raise ValueError(f"rate must be > 0 bytes/s, got {rate}")
        self.rate = float(rate)
        self.burst = float(burst if burst is not None else max(PIECE, rate / 4))  # 1/4 s of sending
        self._tokens = self.burst
        self._t = time.monotonic()
        self._lock = threading.Lock()

    def take(self, n: int) -> None:
        """Block until `n` bytes may go (a piece larger than the burst waits for its whole size)."""
        with self._lock:
            now = time.monotonic()
            self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate)
            self._t = now
            self._tokens -= n
            wait = -self._tokens / self.rate if self._tokens < 0 else 0.0
        if wait > 0:
            time.sleep(wait)


class Source:
    """The bytes of one upload: a file read piecewise by position (never whole), or a small bytes object
    (a manifest, read once so that what is hashed is what is sent)."""

    def __init__(self, path: Path | None = None, data: bytes | None = None) -> None:
        if (path is None) == (data is None):
            raise ValueError("give a path or data")
        self.path, self.data = path, data
        self._fd: int | None = None

    def __enter__(self) -> Source:
        if self.path is not None:
            self._fd = os.open(self.path, os.O_RDONLY | os.O_CLOEXEC)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def size(self) -> int:
        return len(self.data) if self.data is not None else os.fstat(self._fd).st_size

    def pieces(self, offset: int, n: int):
        """The bytes [offset, offset + n) in pieces of at most PIECE bytes."""
        end = offset + n
        while offset < end:
            k = min(PIECE, end - offset)
            if self.data is not None:
                piece = self.data[offset:offset + k]
            else:
                piece = os.pread(self._fd, k, offset)
            if len(piece) != k:
                raise TusError(f"{self.path}: the file got shorter while being sent", REFUSED)
            yield piece
            offset += k
