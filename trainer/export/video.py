"""MP4 writing for the LeRobot export, through PyAV (the FFmpeg build its wheel ships).

One `VideoFile` holds one camera's frames of consecutive episodes: frame k is shown at k / fps,
so an episode that starts at frame k0 spans [k0 / fps, (k0 + n) / fps) in the file, the
`from_timestamp` / `to_timestamp` LeRobot keeps per episode. Settings default to the ones LeRobot
records with (AV1 by SVT-AV1, CRF 30, a key frame every 2 frames, yuv420p): short GOPs keep random
access cheap, which a training loader that reads one frame here and one there needs.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

# Our names -> (FFmpeg encoder, the codec name a reader reports, as LeRobot's info.json has it).
CODECS = {"libsvtav1": ("libsvtav1", "av1"), "h264": ("libx264", "h264"), "hevc": ("libx265", "hevc")}


class VideoError(Exception):
    """The video cannot be written (a missing encoder, a frame of the wrong size); one line."""


@dataclass(frozen=True)
class VideoSettings:
    codec: str = "libsvtav1"
    crf: int = 30
    gop: int = 2
    pix_fmt: str = "yuv420p"

    def __post_init__(self) -> None:
        if self.codec not in CODECS:
            raise VideoError(f"unknown video codec {self.codec!r} (choose one of {', '.join(CODECS)})")
        if not 0 <= self.crf <= 63:
            raise VideoError(f"crf must be 0..63, got {self.crf}")

    def options(self) -> dict[str, str]:
        opts = {"g": str(self.gop), "crf": str(self.crf)}
        if self.codec == "libsvtav1":
            opts["preset"] = "12"  # SVT-AV1's fastest, as LeRobot uses
        if self.codec == "hevc":
            opts["x265-params"] = "log-level=error"
        return opts

    def info(self, height: int, width: int, fps: int) -> dict[str, Any]:
        """The `info` block of a video feature in meta/info.json (the keys LeRobot writes)."""
        return {"video.height": height, "video.width": width, "video.codec": CODECS[self.codec][1],
                "video.pix_fmt": self.pix_fmt, "video.is_depth_map": False, "video.fps": fps,
                "video.channels": 3, "has_audio": False}


class VideoFile:
    """An MP4 being written, frame by frame (RGB uint8, H x W x 3)."""

    def __init__(self, path: Path, fps: int, height: int, width: int, settings: VideoSettings) -> None:
        import av  # the lerobot-export extra; imported here so the rest of trainer never needs it

        encoder = CODECS[settings.codec][0]
        if encoder not in av.codecs_available:
            raise VideoError(f"this PyAV build has no {encoder} encoder (try --vcodec h264)")
        if height % 2 or width % 2:
            raise VideoError(f"{settings.pix_fmt} needs even image sizes, got {width}x{height}")
        if settings.codec == "libsvtav1":
            os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner to stderr unless told: errors only
        self.path, self.fps, self.shape = path, fps, (height, width, 3)
        path.parent.mkdir(parents=True, exist_ok=True)
        self._av = av
        self._out = av.open(str(path), "w")
        self._stream = self._out.add_stream(encoder, rate=fps, options=settings.options())
        self._stream.width, self._stream.height, self._stream.pix_fmt = width, height, settings.pix_fmt
        self._stream.time_base = Fraction(1, fps)
        self.frames = 0

    def add(self, rgb: np.ndarray) -> None:
        if rgb.shape != self.shape or rgb.dtype != np.uint8:
            raise VideoError(f"{self.path.name}: frame {self.frames} is {rgb.shape} {rgb.dtype}, "
                             f"not {self.shape} uint8")
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts, frame.time_base = self.frames, Fraction(1, self.fps)  # a constant rate: frame k at k / fps
        self._out.mux(self._stream.encode(frame))
        self.frames += 1

    @property
    def seconds(self) -> float:
        return self.frames / self.fps

    def size_bytes(self) -> int:
        return self.path.stat().st_size  # created when the file was opened

    def close(self) -> None:
        if self._out is not None:
            self._out.mux(self._stream.encode(None))  # flush the encoder's delayed frames
            self._out.close()
            self._out = None


def read_frames(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(frames (N, H, W, 3) uint8 RGB, presentation times in s) of an MP4: for checks and tests."""
    import av

    with av.open(str(path)) as f:
        frames, times = [], []
        for frame in f.decode(video=0):
            frames.append(frame.to_ndarray(format="rgb24"))
            times.append(float(frame.pts * frame.time_base))
    return np.stack(frames), np.asarray(times)
