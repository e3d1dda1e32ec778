"""Adapters for real hardware: the UVC cameras (palm and tracking).

A camera is named by a stable identity (`port`): /dev/v4l/by-id/..., /dev/v4l/by-path/..., or
serial:<USB serial>; never a bare /dev/videoN or a number, which change between boots. A video
file or an image-sequence pattern stands in for a camera through the same adapter (tests, and
replaying a site's footage), paced at the configured fps on the recorder clock.

MJPG is passed through untouched (no decode or encode on the mini-PC). Capture times come from
the driver's buffer timestamps where they pass the checks in devices/buffer_stamps.py; otherwise
the recorder uses receipt minus latency_ms. describe() says which, for the episode metadata.
A stereo tracking camera (a ZED Mini) is one UVC camera delivering both eyes side by side: its
frame is stored as delivered, with both eyes' calibrations (devices/stereo_calibration.py).
Gloves and robots have their own driver modules; a kind without one gets a MissingDriver.
"""
from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from contract import topics
from contract.samples import CameraIntrinsics, JpegImage
from contract.stereo import baseline_m
from devices.base import Device, DeviceError, Reading, TopicInfo
from devices.buffer_stamps import DriverTimestamps
from devices.clock import Clock
from devices.config import PalmCameraConfig, TrackingCameraConfig
from devices.discovery import Roots, find_cameras_by_serial
from devices.frame_sources import (
    FrameSource,
    ImageSequenceSource,
    V4L2Source,
    VideoFileSource,
    is_jpeg,
    is_sequence_pattern,
    monotonic_offset_ns,
    resolve_v4l2,
)
from devices.registry import DRIVERS, DeviceContext, MissingDriver
from devices.stereo_calibration import StereoCalibrationError, stereo_pair

log = logging.getLogger(__name__)

WHAT_TO_WRITE = ("write /dev/v4l/by-id/<camera>-video-index0, /dev/v4l/by-path/<usb socket>-video-index0 or "
                 "serial:<USB serial> (`dexwild devices list` prints them)")
VIDEO_SUFFIXES = {".avi", ".mp4", ".mkv", ".mov", ".m4v", ".webm", ".mjpeg", ".mjpg", ".mpg", ".mpeg"}
MAX_BAD_IN_A_ROW = 30  # frames that are not JPEG before the camera counts as failed (and reopens)


@dataclass(frozen=True)
class CameraPort:
    """A validated `port`: kind "v4l2" (a stable device name or serial:<...>), "video" or "images"."""

    kind: str
    value: str


def parse_port(port: object) -> CameraPort:
    """Classify a camera's `port`; ValueError with a one-line reason (and what to write) if refused."""
    if port is None or (isinstance(port, str) and not port.strip()):
        raise ValueError(f"no port configured: {WHAT_TO_WRITE}")
    if isinstance(port, bool) or not isinstance(port, (str, int)):
        raise ValueError(f"port must be text, got {type(port).__name__}: {WHAT_TO_WRITE}")
    text = str(port).strip()
    if isinstance(port, int) or text.isdigit():
        raise ValueError(f"port {text} is a camera number, which changes between boots: {WHAT_TO_WRITE}")
    if re.fullmatch(r"/dev/video\d+", text):
        raise ValueError(f"port {text} is a bare /dev/videoN, which changes between boots: {WHAT_TO_WRITE}")
    if text.startswith("serial:"):
        serial = text[len("serial:"):]
        if not re.fullmatch(r"[\x21-\x7e]{1,126}", serial):  # what a USB serial string descriptor can hold
            raise ValueError(f"port {text!r}: serial: needs the camera's USB serial (printable, no spaces)")
        return CameraPort("v4l2", text)
    if re.match(r"/dev/v4l/by-(id|path)/[^/]+$", text):
        return CameraPort("v4l2", text)
    if text.startswith("/dev/"):
        raise ValueError(f"port {text} is not a stable camera name: {WHAT_TO_WRITE}")
    path = os.path.expanduser(text)
    if is_sequence_pattern(path):
        try:
            path % 0
        except (TypeError, ValueError):
            raise ValueError(f"port {text!r}: an image pattern holds one %d (e.g. frames/%04d.jpg) and no "
                             "other %; write %% for a literal one") from None
        return CameraPort("images", path)
    if Path(path).suffix.lower() in VIDEO_SUFFIXES or Path(path).is_file():
        return CameraPort("video", path)
    raise ValueError(f"port {text!r} is neither a camera ({WHAT_TO_WRITE}) nor a video file or an image "
                     "pattern such as frames/%04d.jpg")


class OpenCVCamera(Device):
    """A UVC camera delivering MJPG, or a file standing in for one; frames are stored as delivered.

    calibrations: (topic, calibration) pairs published latched with the first frame after every
    open (a tracking camera's /tracking/calibration; a stereo one's right eye too). facts: what
    describe() adds once the camera has opened (a stereo camera's layout and baseline).
    """

    def __init__(self, cfg: PalmCameraConfig | TrackingCameraConfig, topic: str, frame: str, clock: Clock,
                 calibrations: Sequence[tuple[str, CameraIntrinsics]] = (), roots: Roots = Roots(),
                 facts: dict | None = None) -> None:
        self.cfg = cfg
        self.name = cfg.name
        self.latency_ns = int(cfg.latency_ms * 1e6)  # used by the recorder for frames without a stamp
        self.clock = clock
        self._topic, self._frame = topic, frame
        self._calibrations = tuple(calibrations)
        self._facts = dict(facts or {})
        self._roots = roots
        try:
            self.port: CameraPort | None = parse_port(cfg.port)
            self._refused = ""
        except ValueError as e:  # reported in health at open; the rest of the rig still records
            self.port, self._refused = None, str(e)
        self._source: FrameSource | None = None
        self._stamps = DriverTimestamps()
        self._period_ns = int(1e9 / cfg.fps)
        self._next_ns: int | None = None
        self._sent_calibration = False
        self._bad_in_a_row = 0
        self.bad_frames = 0  # deliveries that were not a JPEG (skipped)
        self.frames = 0  # JPEG frames handed on since this adapter was made
        self._found: dict = {}

    def topics(self) -> list[TopicInfo]:
        out = [TopicInfo(self._topic, JpegImage, self.cfg.fps)]
        out += [TopicInfo(topic, CameraIntrinsics, 0.0) for topic, _ in self._calibrations]
        return out

    def _make_source(self) -> FrameSource:
        assert self.port is not None
        kind, value = self.port.kind, self.port.value
        if kind == "images":
            return ImageSequenceSource(self.name, value, self.cfg.jpeg_quality)
        if kind == "video":
            return VideoFileSource(self.name, Path(value), self.cfg.jpeg_quality)
        node = resolve_v4l2(self.name, value, lambda s: find_cameras_by_serial(s, self._roots))
        return V4L2Source(self.name, node, value, self.cfg.resolution, self.cfg.fps, self.cfg.controls,
                          self.cfg.jpeg_quality)

    def open(self) -> None:
        if self.port is None:
            raise DeviceError(f"{self.name}: {self._refused}")
        source = self._make_source()
        source.open()
        self._source = source
        self._stamps.reset(monotonic_offset_ns(self.clock.mono_ns()))
        self._next_ns = None
        self._sent_calibration = False
        self._bad_in_a_row = 0
        self._found = source.describe()
        if source.live:
            controls = self._found.get("controls", {})
            for what, got in controls.items():
                if isinstance(got, dict) and got.get("got") != got.get("asked"):
                    log.warning("%s: asked %s %s, the camera took %s", self.name, what, got.get("asked"), got.get("got"))

    def read(self) -> list[Reading]:
        source = self._source
        if source is None:
            raise DeviceError(f"{self.name}: not open")
        frame = source.read()
        if source.live:
            capture = self._stamps.check(frame.stamp_ns, self.clock.mono_ns()).capture_ns
        else:
            capture = self._pace()
        if frame.data is None or not is_jpeg(frame.data):
            self.bad_frames += 1
            self._bad_in_a_row += 1
            if self._bad_in_a_row >= MAX_BAD_IN_A_ROW:
                raise DeviceError(f"{self.name}: {self._bad_in_a_row} deliveries in a row were not JPEG frames")
            return []
        self._bad_in_a_row = 0
        self.frames += 1
        out = [Reading(self._topic, JpegImage(frame.data, self._frame), capture)]
        if not self._sent_calibration:
            out += [Reading(topic, calibration, latched=True) for topic, calibration in self._calibrations]
            self._sent_calibration = True
        return out

    def _pace(self) -> int:
        """Wait for this file frame's turn at cfg.fps on the recorder clock; its capture time."""
        now = self.clock.mono_ns()
        if self._next_ns is None or self._next_ns + self._period_ns < now:  # first, or fell behind: no burst
            self._next_ns = now
        else:
            self._next_ns += self._period_ns
        self.clock.wait_until(self._next_ns)
        return self._next_ns

    def close(self) -> None:
        if self._source is not None:
            self._source.close()
            self._source = None

    def describe(self) -> dict:
        """What this camera found at run time (source, passthrough, timestamps, controls); the last
        connection's while it is disconnected, nothing before it first opened."""
        source = self._source  # read once: the device thread may close it meanwhile
        if source is None and not self._found:
            return {}
        out = {**self._facts, **self._found}
        if source is not None:
            out.update(source.describe())  # what it has found since opening (e.g. frames encoded)
        if self.port is not None and self.port.kind == "v4l2":
            out.update(self._stamps.describe())
        else:
            out.update({"timestamps": "paced",
                        "why": f"a file has no live timing: frames are paced at {self.cfg.fps:g} fps on the recorder clock"})
        if self.bad_frames:
            out["bad_frames"] = self.bad_frames
        return out


@DRIVERS.real(PalmCameraConfig)
def _palm_camera(cfg: PalmCameraConfig, ctx: DeviceContext) -> Device:
    return OpenCVCamera(cfg, topics.palm_image(cfg.side, cfg.role), topics.palm_frame(cfg.side, cfg.role), ctx.clock)


@DRIVERS.real(TrackingCameraConfig)
def _tracking_camera(cfg: TrackingCameraConfig, ctx: DeviceContext) -> Device:
    if cfg.stereo is not None:
        return _stereo_tracking_camera(cfg, ctx)
    if cfg.intrinsics is None:  # reported in the device's health; the rest of the rig still records
        return MissingDriver(cfg, "a real tracking camera needs calibrated intrinsics in the rig config")
    i = cfg.intrinsics
    K = np.array([[i.fx, 0, i.cx], [0, i.fy, i.cy], [0, 0, 1.0]])
    calibration = CameraIntrinsics(cfg.resolution[0], cfg.resolution[1], K, tuple(i.distortion), topics.TRACKING_FRAME)
    return OpenCVCamera(cfg, topics.TRACKING_IMAGE, topics.TRACKING_FRAME, ctx.clock,
                        [(topics.TRACKING_CALIBRATION, calibration)])


def _stereo_tracking_camera(cfg: TrackingCameraConfig, ctx: DeviceContext) -> Device:
    """A stereo camera (e.g. a ZED Mini as a UVC camera): the side-by-side frame as delivered, with
    both eyes' calibrations. The rig loader has made calibration_file absolute (and read it)."""
    try:
        left, right = stereo_pair(cfg)
    except StereoCalibrationError as e:  # reported in health, as a mono camera without intrinsics
        return MissingDriver(cfg, f"a real stereo tracking camera needs its calibration: {e}")
    facts = {"stereo": cfg.stereo.layout, "baseline_m": round(baseline_m(left, right), 6)}
    if cfg.stereo.calibration_file:
        facts["calibration_file"] = Path(cfg.stereo.calibration_file).name
    return OpenCVCamera(cfg, topics.TRACKING_IMAGE, topics.TRACKING_FRAME, ctx.clock,
                        [(topics.TRACKING_CALIBRATION, left), (topics.TRACKING_CALIBRATION_RIGHT, right)], facts=facts)
