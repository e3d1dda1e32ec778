"""Decodes the newest camera frames for the GUI's previews, on a thread of its own.

The GUI thread only turns ready, small RGB arrays into pixmaps; fetching the frames (from the
recorder in this process or over its control socket), JPEG decoding and drawing the detected
markers on the tracking view happen here, a few times a second, at half size.
"""
from __future__ import annotations

import threading

import cv2
import numpy as np

from contract import topics
from contract.frames import upright
from recorder.client import RecorderClient
from recorder.tracking_monitor import REDUCE


def decode_rgb(jpeg: bytes, rotation: int = 0) -> np.ndarray | None:
    """Half-size RGB, turned back upright when the camera is mounted rotated."""
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
    if bgr is None:
        return None
    return np.ascontiguousarray(cv2.cvtColor(upright(bgr, rotation), cv2.COLOR_BGR2RGB))


class PreviewWorker:
    def __init__(self, client: RecorderClient, palm_rotations: dict[str, int], rate_hz: float = 8.0) -> None:
        self._client = client
        self._palm = dict(palm_rotations)  # topic -> mounting rotation
        self._period = 1.0 / rate_hz
        self.tracking_enabled = False  # set by the GUI while the tracking view is open
        self.images: dict[str, np.ndarray] = {}  # replaced whole, read by the GUI thread
        self._seen: dict[str, int] = {}  # topic -> log time of the frame shown: only newer ones are fetched
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="gui-previews", daemon=True)
        self.native_id: int | None = None

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        self.native_id = threading.get_native_id()
        while not self._stop.wait(self._period):
            wanted = list(self._palm) + ([topics.TRACKING_IMAGE] if self.tracking_enabled else [])
            if not wanted:
                continue
            try:
                frames = self._client.latest_jpegs(wanted, dict(self._seen))
            except Exception:  # a recorder gone or refusing: the status poll reports it, previews wait
                continue
            images = dict(self.images)
            for topic, (log_time_ns, jpeg) in frames.items():
                self._seen[topic] = log_time_ns
                rgb = decode_rgb(jpeg, self._palm.get(topic, 0))
                if rgb is None:
                    continue
                images[topic] = self._draw_markers(rgb) if topic == topics.TRACKING_IMAGE else rgb
            self.images = images

    def _draw_markers(self, rgb: np.ndarray) -> np.ndarray:
        tracking = self._client.tracking_state()
        if tracking is None:
            return rgb
        # A stereo camera's right-eye markers are in full-frame pixels too (x from the eye width on).
        for marker_id, corners in [*tracking.corners.items(), *tracking.corners_right.items()]:
            pts = (np.array(corners) / REDUCE).astype(np.int32)
            cv2.polylines(rgb, [pts], True, (0, 230, 118), 2, cv2.LINE_AA)
            cv2.putText(rgb, str(marker_id), tuple(int(v) for v in pts[0]), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 235, 59), 2)
        return rgb
