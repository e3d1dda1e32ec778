"""One monotonic host clock for every stream, translated to Unix ns by an offset fixed per session.

Fixing the offset once means a wall-clock step (NTP, a user changing the time) can never reorder
messages inside a session: log_time = monotonic + offset, always non-decreasing per stream.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Clock:
    offset_ns: int = field(default_factory=lambda: time.time_ns() - time.monotonic_ns())

    @staticmethod
    def mono_ns() -> int:
        return time.monotonic_ns()

    def to_unix_ns(self, mono_ns: int) -> int:
        return mono_ns + self.offset_ns

    def now_unix_ns(self) -> int:
        return self.to_unix_ns(time.monotonic_ns())

    def stamp(self, receipt_mono_ns: int, capture_mono_ns: int | None, latency_ns: int) -> tuple[int, int]:
        """(log_time, publish_time) in Unix ns for a reading received at receipt_mono_ns.

        publish_time is the capture estimate: the device's own timestamp (already on the host
        monotonic clock) where it gives one, else receipt minus the configured stream latency.
        """
        capture = capture_mono_ns if capture_mono_ns is not None else receipt_mono_ns - latency_ns
        return self.to_unix_ns(receipt_mono_ns), self.to_unix_ns(capture)
