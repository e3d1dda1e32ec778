"""Live check that the tracking camera sees each wrist cube, for the collector (GUI, status).

A thread of its own looks at the newest tracking frame a few times a second, decodes it at half
size (libjpeg scales while decoding, so this costs a fraction of a full decode) and runs the ArUco
detector. It only says "seen / not seen" and keeps the share of the current episode with the cube
seen; the accurate pose comes later, on the server. It reads camera frames, never simulated truth.

A stereo camera's frames hold both eyes side by side (left|right): each half is searched on its
own (no marker can then be pieced together across the seam), a cube counts as seen when either eye
sees it, and every corner stays in full-frame pixels, so the GUI draws them on the whole frame.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Callable

import cv2
import numpy as np

from contract.wrist_cube import DICTIONARY, wrist_cube
from devices.clock import Clock
from recorder.cache import Stamped

REDUCE = 2  # decode at 1/2 size (cv2.IMREAD_REDUCED_GRAYSCALE_2)


@dataclass(frozen=True)
class TrackingState:
    seen: dict[str, bool]  # per side: the cube is detected in the newest analysed frame
    markers: dict[str, tuple[int, ...]]  # per side: the marker ids detected
    frame_age_s: float | None  # how old the analysed frame is (None: no frame yet)
    episode_share: dict[str, float | None]  # per side: share of analysed frames of this episode with the cube seen
    checks_per_s: float
    corners: dict[int, list[list[float]]] = field(default_factory=dict)  # marker id -> 4 corners, full-size pixels
    # A stereo camera: the markers its right eye sees, corners in full-frame pixels (right half);
    # `corners` then holds the left eye's.
    corners_right: dict[int, list[list[float]]] = field(default_factory=dict)


class TrackingMonitor:
    def __init__(self, latest_frame: Callable[[], Stamped | None], sides: tuple[str, ...], clock: Clock | None = None,
                 rate_hz: float = 8.0, stereo: bool = False) -> None:
        self._latest = latest_frame
        self._stereo = stereo  # frames are two eyes side by side
        self.clock = clock or Clock()
        self._ids = {s: set(wrist_cube(s).marker_ids) for s in sides}
        self._period = 1.0 / rate_hz
        params = cv2.aruco.DetectorParameters()
        params.minMarkerDistanceRate = 0.05  # OpenCV's 0.125 drops one of two adjacent cube faces
        self._detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(DICTIONARY), params)
        self._stop = self.clock.event()
        self._thread = self.clock.thread(self._run, "tracking-monitor")
        self._lock = threading.Lock()
        self._state = TrackingState({s: False for s in sides}, {s: () for s in sides}, None, {s: None for s in sides}, 0.0)
        self._counts: dict[str, list[int]] | None = None  # per side [seen, analysed] while recording
        self._last_log_ns = 0
        self._check_times: list[int] = []
        self.native_id: int | None = None  # for per-thread CPU accounting in benchmarks

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self.clock.join(self._thread, 2.0)

    def episode_started(self) -> None:
        with self._lock:
            self._counts = {s: [0, 0] for s in self._ids}

    def episode_stopped(self) -> dict[str, float | None]:
        """The episode's tracked share per side (None where no frame was analysed)."""
        with self._lock:
            counts, self._counts = self._counts, None
        return _shares(counts) if counts else {s: None for s in self._ids}

    def state(self) -> TrackingState:
        with self._lock:
            return self._state

    def _run(self) -> None:
        self.native_id = threading.get_native_id()
        while not self.clock.wait(self._stop, self._period):
            item = self._latest()
            if item is None or item.log_time_ns == self._last_log_ns:
                continue
            self._last_log_ns = item.log_time_ns
            self._analyse(item, self.clock.mono_ns())

    def _detect(self, img: np.ndarray, x_offset: int = 0) -> dict[int, list[list[float]]]:
        """Marker id -> its 4 corners in full-size pixels, for a reduced image whose left edge is
        `x_offset` reduced pixels into the frame."""
        corners, ids, _ = self._detector.detectMarkers(img)
        if ids is None:
            return {}
        return {int(i): ((c.reshape(4, 2) + [x_offset, 0]) * REDUCE).tolist() for i, c in zip(ids.ravel(), corners)}

    def _analyse(self, item: Stamped, now: int) -> None:
        img = cv2.imdecode(np.frombuffer(item.payload.data, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_2)
        if img is None:
            return
        if self._stereo:
            half = img.shape[1] // 2
            corners, right = self._detect(img[:, :half]), self._detect(img[:, half:], half)
        else:
            corners, right = self._detect(img), {}
        found = set(corners) | set(right)
        seen = {s: bool(found & ids_) for s, ids_ in self._ids.items()}
        markers = {s: tuple(sorted(found & ids_)) for s, ids_ in self._ids.items()}
        self._check_times = [t for t in self._check_times if now - t < 2_000_000_000] + [now]
        span_s = (now - self._check_times[0]) / 1e9
        rate = (len(self._check_times) - 1) / span_s if span_s > 0 else 0.0
        age = max(0.0, (self.clock.to_unix_ns(now) - item.log_time_ns) / 1e9)
        with self._lock:
            if self._counts is not None:
                for s, ok in seen.items():
                    self._counts[s][0] += ok
                    self._counts[s][1] += 1
            share = _shares(self._counts) if self._counts is not None else {s: None for s in self._ids}
            self._state = TrackingState(seen, markers, round(age, 3), share, round(rate, 2), corners, right)


def _shares(counts: dict[str, list[int]]) -> dict[str, float | None]:
    return {s: (c[0] / c[1] if c[1] else None) for s, c in counts.items()}
