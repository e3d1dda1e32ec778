"""Where a camera's JPEG frames come from: a UVC camera (OpenCV's V4L2 backend, MJPG passed through
untouched), or a stand-in that replays footage: a video file or an image-sequence pattern.

Each source gives `Frame`s: the JPEG bytes as delivered (None when what came was not a frame, which
the camera counts), and for a live camera the driver's buffer timestamp. Files have no live timing:
the camera paces them (devices/real.py). Every failure is a DeviceError with a one-line reason.
"""
from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from devices.base import DeviceError
from devices.config import CameraSettings

# OpenCV's V4L2 backend waits in select() for a frame up to this many seconds (default 10), read
# once per process (a static in cap_v4l.cpp's tryIoctl), from the environment: set before the
# first V4L2 capture, so a camera that stops delivering is noticed in about a second.
SELECT_TIMEOUT_ENV = "OPENCV_VIDEOIO_V4L_SELECT_TIMEOUT"
SELECT_TIMEOUT_S = 1
V4L2_EXPOSURE_MANUAL = 1  # V4L2_CID_EXPOSURE_AUTO menu: 0 auto, 1 manual, 3 aperture priority
EXPOSURE_UNIT_US = 100  # V4L2_CID_EXPOSURE_ABSOLUTE counts 100 microseconds
JPEG_SOI, JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
MJPEG_FOURCCS = {"MJPG", "JPEG", "MJPA", "AVRN", "LJPG", "DMB1"}


@dataclass(frozen=True)
class Frame:
    data: bytes | None  # JPEG bytes; None: the source delivered something that is not a JPEG
    stamp_ns: int | None = None  # driver buffer timestamp on the host monotonic clock (live only)


class FrameSource(Protocol):
    live: bool  # True: frames arrive at the camera's pace; False: the reader paces them

    def open(self) -> None: ...

    def read(self) -> Frame: ...

    def close(self) -> None: ...

    def describe(self) -> dict: ...


def is_jpeg(data: bytes) -> bool:
    """Starts with SOI and has an EOI (a camera may pad after it; a truncated frame has none)."""
    return data[:2] == JPEG_SOI and data.rfind(JPEG_EOI, 2) != -1


def _fourcc_text(value: float) -> str:
    code = int(value) & 0xFFFFFFFF
    return code.to_bytes(4, "little").decode("ascii", "replace").rstrip("\x00 ") or "?"


def _encode(image: Any, quality: int) -> bytes | None:
    import cv2

    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return buf.tobytes() if ok else None


# ---- a UVC camera ------------------------------------------------------------------------------
class V4L2Source:
    """A UVC camera at a /dev/videoN node (resolved from a stable name by the caller), MJPG."""

    live = True

    def __init__(self, name: str, node: str, port: str, resolution: tuple[int, int], fps: float,
                 controls: CameraSettings, quality: int = 90) -> None:
        self.name, self.node, self.port = name, node, port
        self.quality = int(quality)  # for frames the camera does not give as JPEG
        self._raw = False
        self.resolution, self.fps, self.controls = tuple(resolution), fps, controls
        self._cap = None
        self._found: dict = {}
        self._decoded = 0

    def open(self) -> None:
        import cv2

        os.environ.setdefault(SELECT_TIMEOUT_ENV, str(SELECT_TIMEOUT_S))
        cap = cv2.VideoCapture(self.node, cv2.CAP_V4L2)
        if not cap.isOpened():
            cap.release()
            raise DeviceError(f"{self.name}: cannot open the camera at {self.port} ({self.node}): busy or not a camera")
        self._cap = cap
        w, h = self.resolution
        cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, SELECT_TIMEOUT_S * 1000)  # where the backend has it
        got, size = self._ask(cap, "MJPG", convert_rgb=0)  # hand us the MJPG bytes; never decode
        self._raw = False
        if got != "MJPG" or size != (w, h):
            # A camera without MJPG at this size (a ZED Mini gives only YUYV): take the decoded
            # colour frames and encode each once, which costs CPU (docs/devices/stereo.md).
            got2, size2 = self._ask(cap, "YUYV", convert_rgb=1)
            if got2 != "YUYV" or size2 != (w, h):
                self.close()
                raise DeviceError(f"{self.name}: the camera gives {got} {size[0]}x{size[1]}, not MJPG or YUYV {w}x{h} "
                                  "(its modes: `dexwild devices list`)")
            self._raw = True
        cap.set(cv2.CAP_PROP_FPS, self.fps)  # after the format: setting one may reset the frame rate
        self._found = {
            "source": "v4l2", "node": self.node,
            "jpeg": f"encoded once at quality {self.quality} (the camera gives YUYV)" if self._raw else "passthrough",
            "camera_fps": round(cap.get(cv2.CAP_PROP_FPS), 3),
            "read_timeout_s": _env_int(SELECT_TIMEOUT_ENV, 10),
            "controls": self._apply_controls(cap),
        }

    def _ask(self, cap: Any, fourcc: str, convert_rgb: int) -> tuple[str, tuple[int, int]]:
        """Ask for a pixel format at the configured size; returns what the camera then gives."""
        import cv2

        w, h = self.resolution
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, w)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
        cap.set(cv2.CAP_PROP_CONVERT_RGB, convert_rgb)
        got = _fourcc_text(cap.get(cv2.CAP_PROP_FOURCC))
        return got, (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))

    def _apply_controls(self, cap: Any) -> dict:
        """Set exposure and gain from the config and read back what the camera accepted."""
        import cv2

        cap.set(cv2.CAP_PROP_MODE, 0)  # raw V4L2 control values, not OpenCV's [0, 1) normalisation
        out: dict = {}
        c = self.controls
        if c.exposure_us is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_EXPOSURE_MANUAL)  # before the time, or it is ignored
            cap.set(cv2.CAP_PROP_EXPOSURE, max(1, round(c.exposure_us / EXPOSURE_UNIT_US)))
            got = cap.get(cv2.CAP_PROP_EXPOSURE)
            mode = cap.get(cv2.CAP_PROP_AUTO_EXPOSURE)
            out["exposure_us"] = {"asked": c.exposure_us, "got": got * EXPOSURE_UNIT_US if got >= 0 else None}
            out["auto_exposure"] = "manual" if mode == V4L2_EXPOSURE_MANUAL else (None if mode < 0 else int(mode))
        if c.gain is not None:
            cap.set(cv2.CAP_PROP_GAIN, c.gain)
            got = cap.get(cv2.CAP_PROP_GAIN)
            out["gain"] = {"asked": c.gain, "got": got if got >= 0 else None}
        return out

    def read(self) -> Frame:
        import cv2

        if self._cap is None:
            raise DeviceError(f"{self.name}: not open")
        if not self._cap.grab():  # ENODEV at once when unplugged; a silent camera after the select timeout
            raise DeviceError(f"{self.name}: no frame (unplugged?)")
        stamp_ms = self._cap.get(cv2.CAP_PROP_POS_MSEC)  # buffer timestamp of the frame just grabbed
        ok, buf = self._cap.retrieve()
        if not ok or buf is None:
            raise DeviceError(f"{self.name}: no frame (unplugged?)")
        stamp = int(round(stamp_ms * 1e6)) if stamp_ms and stamp_ms > 0 else None
        if buf.ndim == 1 or buf.shape[0] == 1:  # the MJPG bytes as the camera encoded them
            return Frame(buf.tobytes(), stamp)
        self._decoded += 1  # YUYV, or the backend decoded anyway: encode once so the file holds JPEG
        if not self._raw:
            self._found["jpeg"] = f"encoded once at quality {self.quality} (the backend decoded the MJPG)"
        return Frame(_encode(buf, self.quality), stamp)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def describe(self) -> dict:
        return dict(self._found)


def _env_int(name: str, default: int) -> int:
    try:
        return int(os.environ.get(name, default))
    except ValueError:
        return default


# ---- stand-ins: files ---------------------------------------------------------------------------
class _FileWatch:
    """A replayed file stands in for a camera: it is 'unplugged' while it is gone (renamed away,
    on a removed drive), and a different file at the same path is a new connection."""

    def __init__(self, name: str, path: Path) -> None:
        self.name, self.path = name, path
        self._ino: tuple[int, int] | None = None

    def arm(self) -> None:
        st = self._stat()
        self._ino = (st.st_dev, st.st_ino)

    def _stat(self) -> os.stat_result:
        try:
            return os.stat(self.path)
        except OSError:
            raise DeviceError(f"{self.name}: no frame (unplugged?): {self.path} is gone") from None

    def check(self) -> None:
        st = self._stat()
        if (st.st_dev, st.st_ino) != self._ino:
            raise DeviceError(f"{self.name}: {self.path} was replaced; reopening")


class VideoFileSource:
    """A video file. MJPEG inside (an AVI from a camera, cv2.VideoWriter with fourcc MJPG): its
    JPEG packets are passed through (FFmpeg raw mode); any other codec is decoded and encoded once
    at `quality`. Plays in a loop."""

    live = False

    def __init__(self, name: str, path: Path, quality: int) -> None:
        self.name, self.path, self.quality = name, Path(path), quality
        self._watch = _FileWatch(name, self.path)
        self._cap = None
        self._passthrough = False
        self._codec = "?"
        self.loops = 0

    def open(self) -> None:
        self._watch.arm()
        self._open_capture()
        self.loops = 0

    def _open_capture(self) -> None:
        import cv2

        cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not cap.isOpened():
            cap.release()
            raise DeviceError(f"{self.name}: {self.path} is not a video file OpenCV can read")
        self._codec = _fourcc_text(cap.get(cv2.CAP_PROP_FOURCC)).upper()
        # Raw mode hands out the container's packets: for MJPEG each one is a complete JPEG.
        self._passthrough = self._codec in MJPEG_FOURCCS and bool(cap.set(cv2.CAP_PROP_FORMAT, -1))
        self._cap = cap

    def read(self) -> Frame:
        if self._cap is None:
            raise DeviceError(f"{self.name}: not open")
        self._watch.check()
        ok, buf = self._cap.read()
        if not ok or buf is None:  # the end: play it again
            self._cap.release()
            self._open_capture()
            self.loops += 1
            ok, buf = self._cap.read()
            if not ok or buf is None:
                raise DeviceError(f"{self.name}: no frame in {self.path}")
        if self._passthrough:
            return Frame(buf.tobytes())
        return Frame(_encode(buf, self.quality))

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def describe(self) -> dict:
        jpeg = "passthrough" if self._passthrough else f"encoded once (the file holds {self._codec}, not MJPEG)"
        return {"source": "video file", "path": str(self.path), "codec": self._codec, "jpeg": jpeg, "loop": True}


_PATTERN = re.compile(r"%0?\d*d")
FIRST_INDEX_LIMIT = 1000  # an image sequence starts at some index in 0..1000 (as cv2.CAP_IMAGES looks)


def is_sequence_pattern(text: str) -> bool:
    return len(_PATTERN.findall(text)) == 1


class ImageSequenceSource:
    """Numbered images (`frames/%04d.jpg`): JPEG files are passed through byte for byte, other
    formats (PNG, ...) decoded and encoded once at `quality`. Plays in a loop."""

    live = False

    def __init__(self, name: str, pattern: str, quality: int) -> None:
        self.name, self.pattern, self.quality = name, pattern, quality
        self._first = self._count = self._i = 0
        self._watch: _FileWatch | None = None
        self._encoded = 0
        self.loops = 0

    def _path(self, i: int) -> Path:
        return Path(self.pattern % i)

    def open(self) -> None:
        first = next((i for i in range(FIRST_INDEX_LIMIT + 1) if self._path(i).is_file()), None)
        if first is None:
            raise DeviceError(f"{self.name}: no frame (unplugged?): no image matches {self.pattern}")
        count = 1
        while self._path(first + count).is_file():
            count += 1
        self._first, self._count, self._i = first, count, 0
        # The sequence's folder is what a drive or a rename takes away.
        self._watch = _FileWatch(self.name, self._path(first).resolve().parent)
        self._watch.arm()
        self.loops = 0

    def read(self) -> Frame:
        if self._watch is None:
            raise DeviceError(f"{self.name}: not open")
        self._watch.check()
        path = self._path(self._first + self._i)
        try:
            data = path.read_bytes()
        except OSError:
            raise DeviceError(f"{self.name}: no frame (unplugged?): {path} is gone") from None
        self._i += 1
        if self._i >= self._count:
            self._i = 0
            self.loops += 1
        if data[:2] == JPEG_SOI:
            return Frame(data)
        import cv2
        import numpy as np

        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            return Frame(None)  # not an image: counted by the camera
        self._encoded += 1
        return Frame(_encode(image, self.quality))

    def close(self) -> None:
        self._watch = None

    def describe(self) -> dict:
        jpeg = "passthrough" if not self._encoded else f"encoded once ({self._encoded} frames were not JPEG files)"
        return {"source": "image sequence", "pattern": self.pattern, "frames": self._count, "jpeg": jpeg,
                "loop": True}


def resolve_v4l2(name: str, port: str, serial_lookup: Any) -> str:
    """The /dev/videoN node a stable port names now (unplugged: DeviceError)."""
    if port.startswith("serial:"):
        serial = port[len("serial:"):]
        nodes = serial_lookup(serial)
        if not nodes:
            raise DeviceError(f"{name}: no camera with USB serial {serial} (unplugged?)")
        if len(nodes) > 1:
            raise DeviceError(f"{name}: USB serial {serial} is on {len(nodes)} cameras ({', '.join(nodes)}): "
                              "give each its /dev/v4l/by-path/... port instead")
        return nodes[0]
    if not os.path.exists(port):
        raise DeviceError(f"{name}: no camera at {port} (unplugged?)")
    return os.path.realpath(port)


def monotonic_offset_ns(clock_mono_ns: int) -> int:
    """recorder clock - host monotonic clock, now (0 for the live Clock): driver stamps are on the latter."""
    return clock_mono_ns - time.monotonic_ns()
