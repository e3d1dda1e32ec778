"""Decodes the newest camera frames for the GUI's previews, on a thread of its own.

The GUI thread only turns ready, small RGB arrays into pixmaps; fetching the frames (from the
recorder in this process or over its control socket), JPEG decoding and drawing the detected
markers on the tracking view happen here, a few times a second, at half size.

The tracking view's outlines are found on the very frame shown (the same ArUco detection the
recorder's live check runs), not taken from the recorder's last check: that check looks at
another frame, so its corners sat beside a moving cube.
"""
from __future__ import annotations

import threading

import cv2
import numpy as np

from contract import topics
from contract.frames import upright
from contract.wrist_cube import DICTIONARY, wrist_cube
from recorder.client import RecorderClient

EDGE_SHARE = 0.12  # a cube last seen this close to the frame's edge has left the view (not turned away)
_GREEN, _YELLOW = (0, 230, 118), (255, 235, 59)


def decode_rgb(jpeg: bytes, rotation: int = 0) -> np.ndarray | None:
    """Half-size RGB, turned back upright when the camera is mounted rotated."""
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
    if bgr is None:
        return None
    return np.ascontiguousarray(cv2.cvtColor(upright(bgr, rotation), cv2.COLOR_BGR2RGB))


class PreviewWorker:
    def __init__(self, client: RecorderClient, palm_rotations: dict[str, int], rate_hz: float = 8.0,
                 sides: tuple[str, ...] = ()) -> None:
        self._client = client
        self._ids = {s: set(wrist_cube(s).marker_ids) for s in sides}
        params = cv2.aruco.DetectorParameters()
        params.minMarkerDistanceRate = 0.05  # as the recorder's check: two adjacent cube faces both count
        self._detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(DICTIONARY), params)
        # Per side, on the tracking frame shown: (seen, where it was last seen as a share of the
        # frame (x, y), or None before it ever was). Replaced whole, read by the GUI thread.
        self.cubes: dict[str, tuple[bool, tuple[float, float] | None]] = {s: (False, None) for s in sides}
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
        """Outline each detected face on this frame and name its hand (LEFT/RIGHT) beside the cube."""
        corners, ids, _ = self._detector.detectMarkers(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        found = {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}
        h, w = rgb.shape[:2]
        cubes = dict(self.cubes)
        for side, side_ids in self._ids.items():
            faces = [found[i] for i in found if i in side_ids]
            if not faces:
                cubes[side] = (False, cubes.get(side, (False, None))[1])
                continue
            for pts in faces:
                cv2.polylines(rgb, [pts.astype(np.int32)], True, _GREEN, 2, cv2.LINE_AA)
            allpts = np.concatenate(faces)
            cx, cy = allpts.mean(axis=0)
            cubes[side] = (True, (float(cx / w), float(cy / h)))
            x, y = int(allpts[:, 0].min()), int(allpts[:, 1].min()) - 8
            cv2.putText(rgb, side.upper(), (max(x, 0), max(y, 16)), cv2.FONT_HERSHEY_SIMPLEX, 0.7, _YELLOW, 2, cv2.LINE_AA)
        self.cubes = cubes
        return rgb


def cube_hint(seen: bool, last_at: tuple[float, float] | None) -> str:
    """What to do about a cube the tracking camera does not see: left the view, or turned away."""
    if seen:
        return ""
    if last_at is not None and min(last_at[0], last_at[1], 1 - last_at[0], 1 - last_at[1]) < EDGE_SHARE:
        return "step back into view"
    return "turn the wrist so the cube faces the camera"
