"""`dexwild calibrate`: a camera's intrinsics from a recorded ChArUco board sequence (a video file,
an image pattern or folder, or an episode .mcap), written as the `intrinsics:` block of the rig YAML
with the quality figures as comments (docs/devices/calibration.md). A stereo tracking camera (with a
`stereo:` block; left|right side-by-side frames) gets both eyes and the pair's extrinsics, written as
the `intrinsics:` (left eye) and `stereo:` blocks (devices/stereo_calibrate.py). Refuses, in one line
that says what to do, when the sequence cannot give trustworthy intrinsics (devices/calibration.py).

Recording: record the board with `dexwild record` (a stereo camera's /tracking/image frames are
left|right as delivered) or the camera's own tool, then calibrate from the file.
"""
from __future__ import annotations

import argparse
import glob
import math
import os
import sys
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from app.config import load_rig_config
from app.headless import UsageError
from contract import topics
from devices.calibration import (
    BoardDetector,
    BoardSpec,
    CalibrationRefused,
    CalibrationResult,
    Detection,
    Gates,
    board_image,
    calibrate_view,
)
from devices.config import PalmCameraConfig, TrackingCameraConfig
from devices.frame_sources import is_sequence_pattern
from devices.stereo_calibrate import (
    StereoCalibrationResult,
    StereoGates,
    calibrate_stereo,
    detect_pair,
)

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}
DEFAULT_EVERY_VIDEO = 5  # consecutive video frames are near-duplicates; detection is the slow part


def add_arguments(p: argparse.ArgumentParser) -> None:
    board, gates = BoardSpec(), Gates()
    p.add_argument("--config", help="rig config (YAML): the camera's resolution")
    p.add_argument("--camera", help="the camera's device name in the rig config")
    p.add_argument("--input", help="a video file, an image pattern (frames/*.png, frames/%%04d.png), a folder of "
                   "images, or an episode .mcap (the camera's image topic)")
    p.add_argument("--out", help="where to write the intrinsics YAML (default: <camera>-intrinsics.yaml)")
    p.add_argument("--every", type=int, help=f"use every Nth frame (default 1 for images, {DEFAULT_EVERY_VIDEO} "
                   "for a video or an episode)")
    p.add_argument("--squares-x", type=int, default=board.squares_x, help=f"board squares across (default {board.squares_x})")
    p.add_argument("--squares-y", type=int, default=board.squares_y, help=f"board squares down (default {board.squares_y})")
    p.add_argument("--square", type=float, default=board.square_m,
                   help=f"square side as printed, metres (default {board.square_m}); measure it")
    p.add_argument("--marker", type=float, default=board.marker_m, help=f"marker side, metres (default {board.marker_m})")
    p.add_argument("--dictionary", default=board.dictionary, help=f"ArUco dictionary (default {board.dictionary})")
    p.add_argument("--legacy-pattern", action="store_true", help="a board from OpenCV < 4.6 or calib.io (even rows)")
    p.add_argument("--max-rms", type=float, default=gates.max_rms_px,
                   help=f"refuse above this RMS reprojection error, pixels (default {gates.max_rms_px})")
    p.add_argument("--min-views", type=int, default=gates.min_views,
                   help=f"refuse with fewer usable views (default {gates.min_views})")
    p.add_argument("--board-image", metavar="PNG", help="write the board to print (at --dpi) and exit if no --input")
    p.add_argument("--dpi", type=float, default=300.0, help="--board-image resolution (default 300)")


def board_spec(args: argparse.Namespace) -> BoardSpec:
    spec = BoardSpec(squares_x=args.squares_x, squares_y=args.squares_y, square_m=args.square,
                     marker_m=args.marker, dictionary=args.dictionary.upper(), legacy_pattern=args.legacy_pattern)
    if not spec.dictionary.startswith("DICT_"):
        spec = replace(spec, dictionary="DICT_" + spec.dictionary)
    try:
        spec.validate()
    except ValueError as e:
        raise UsageError(str(e)) from None
    return spec


def find_camera(rig, name: str) -> PalmCameraConfig | TrackingCameraConfig:
    cameras = [d for d in rig.devices if isinstance(d, (PalmCameraConfig, TrackingCameraConfig))]
    for d in cameras:
        if d.name == name:
            return d
    raise UsageError(f"no camera named {name!r} in the rig config; its cameras: {', '.join(d.name for d in cameras)}")


def camera_topic(cam: PalmCameraConfig | TrackingCameraConfig) -> str:
    if isinstance(cam, TrackingCameraConfig):
        return topics.TRACKING_IMAGE
    return topics.palm_image(cam.side, cam.role)


# ---- reading the sequence --------------------------------------------------------------------
def _video_frames(source: str, what: str) -> Iterator[np.ndarray]:
    cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        raise UsageError(f"{what}: cannot be read as a video or an image sequence")
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                return
            yield frame
    finally:
        cap.release()


def _image_frames(paths: list[str]) -> Iterator[np.ndarray]:
    for path in paths:
        image = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise UsageError(f"{path}: not an image OpenCV can read")
        yield image


def _episode_frames(path: Path, topic: str) -> Iterator[np.ndarray]:
    from contract.reader import EpisodeReader, EpisodeReadError

    try:
        with EpisodeReader(path) as reader:
            if reader.topic_counts().get(topic, 0) == 0:
                raise UsageError(f"{path.name}: no {topic} images (topics: {', '.join(sorted(reader.topic_counts()))})")
            for message in reader.messages([topic]):
                image = cv2.imdecode(np.frombuffer(message.payload.data, np.uint8), cv2.IMREAD_GRAYSCALE)
                if image is not None:  # a frame the camera garbled is skipped, as a frame without the board
                    yield image
    except EpisodeReadError as e:
        raise UsageError(str(e)) from None


def read_frames(text: str, topic: str) -> tuple[Iterator[np.ndarray], bool]:
    """The input's frames (grey or colour) and whether it is a video-like stream (for --every)."""
    path = Path(os.path.expanduser(text))
    if path.is_dir():
        paths = sorted(str(p) for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not paths:
            raise UsageError(f"{text}: no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in this folder")
        return _image_frames(paths), False
    if glob.has_magic(str(path)):
        paths = sorted(glob.glob(str(path)))
        if not paths:
            raise UsageError(f"{text}: no file matches")
        return _image_frames(paths), False
    if is_sequence_pattern(str(path)):
        return _video_frames(str(path), text), False
    if not path.is_file():
        raise UsageError(f"{text}: no such file or folder")
    if path.suffix.lower() == ".mcap":
        return _episode_frames(path, topic), True
    if path.suffix.lower() in IMAGE_SUFFIXES:
        raise UsageError(f"{text}: one image; give a folder or a pattern of many views")
    return _video_frames(str(path), text), True


def _checked_frames(frames: Iterator[np.ndarray], every: int, resolution: tuple[int, int], camera: str,
                    stereo: bool = False) -> Iterator[tuple[int, np.ndarray]]:
    """Every `every`th frame with its number, each of the camera's configured size."""
    for i, frame in enumerate(frames):
        if i % every:
            continue
        size = (frame.shape[1], frame.shape[0])
        if size != tuple(resolution):
            eyes = f" (both eyes side by side, 2 x {resolution[0] // 2}x{resolution[1]})" if stereo else ""
            raise CalibrationRefused(
                f"frame {i} is {size[0]}x{size[1]} but {camera} records at {resolution[0]}x{resolution[1]}{eyes}: "
                "record the board at the camera's configured resolution (intrinsics hold at one resolution only)")
        yield i, frame


def detect_all(frames: Iterator[np.ndarray], detector: BoardDetector, every: int,
               resolution: tuple[int, int], camera: str) -> tuple[list[Detection], int]:
    """Detections in every `every`th frame, and how many frames were looked at."""
    detections = [detector.detect(frame, i) for i, frame in _checked_frames(frames, every, resolution, camera)]
    return detections, len(detections)


def detect_all_stereo(frames: Iterator[np.ndarray], detector: BoardDetector, every: int,
                      resolution: tuple[int, int], camera: str) -> tuple[list[Detection], list[Detection], int]:
    """Left- and right-half detections in every `every`th side-by-side frame, and how many were looked at."""
    left: list[Detection] = []
    right: list[Detection] = []
    for i, frame in _checked_frames(frames, every, resolution, camera, stereo=True):
        a, b = detect_pair(detector, frame, i)
        left.append(a)
        right.append(b)
    return left, right, len(left)


def is_stereo(cam: PalmCameraConfig | TrackingCameraConfig) -> bool:
    return isinstance(cam, TrackingCameraConfig) and cam.stereo is not None


# ---- the output ------------------------------------------------------------------------------
def _num(value: float, decimals: int) -> str:
    """A YAML float with a decimal point and no exponent (PyYAML reads 1e-05 as a string)."""
    text = f"{value:.{decimals}f}".rstrip("0")
    text = text + "0" if text.endswith(".") else text
    return "0.0" if text in ("-0.0", "") else text


def _fit_comments(result: CalibrationResult, gates: Gates, eye: str = "") -> list[str]:
    """The quality figures of one camera's (or one eye's, `eye` naming it) fit, as comment lines."""
    std = result.std_intrinsics
    tilted = sum(t > gates.tilt_deg for t in result.tilts_deg)
    lead = f"# {eye}: " if eye else "# "
    return [
        f"{lead}RMS reprojection error {result.rms_px:.3f} px over {result.views} views"
        + (f" ({result.dropped_outliers} outlier views dropped)" if result.dropped_outliers else ""),
        (f"{lead}coverage {result.coverage:.0%} of a {gates.grid}x{gates.grid} image grid; {tilted} views tilted "
         f"more than {gates.tilt_deg:g} deg (max {max(result.tilts_deg):.0f} deg)"),
        (f"{lead}standard deviation: fx {std[0]:.2f} px ({std[0] / result.fx:.2%}), fy {std[1]:.2f} px "
         f"({std[1] / result.fy:.2%}), cx {std[2]:.2f} px, cy {std[3]:.2f} px"),
    ]


def _intrinsics_lines(key: str, result: CalibrationResult, indent: str = "") -> list[str]:
    """An IntrinsicsConfig block: `key:` then fx fy cx cy distortion."""
    return [
        f"{indent}{key}:",
        f"{indent}  fx: {_num(result.fx, 3)}",
        f"{indent}  fy: {_num(result.fy, 3)}",
        f"{indent}  cx: {_num(result.cx, 3)}",
        f"{indent}  cy: {_num(result.cy, 3)}",
        f"{indent}  distortion: [{', '.join(_num(float(k), 8) for k in result.distortion)}]",
    ]


def intrinsics_yaml(result: CalibrationResult, cam: PalmCameraConfig | TrackingCameraConfig, spec: BoardSpec,
                    gates: Gates, frames: int, source: str) -> str:
    w, h = result.image_size
    when = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    if isinstance(cam, TrackingCameraConfig):
        paste = [f"# Paste the intrinsics block below under the device `{cam.name}` in the rig YAML, indented",
                 "# to its other fields (replacing any intrinsics: there). Valid at this resolution only."]
    else:
        paste = [f"# {cam.name} is a palm camera: the rig config has no intrinsics field for palm cameras yet,",
                 "# so keep this file with the rig's records (do not paste it into the rig YAML)."]
    lines = [
        f"# dexwild calibrate: {cam.name} at {w}x{h}, {when}",
        f"# input: {source} ({frames} frames looked at)",
        f"# board: {spec.describe()}",
        *_fit_comments(result, gates),
        "# distortion: OpenCV plumb_bob k1 k2 p1 p2 k3",
        *paste,
        *_intrinsics_lines("intrinsics", result),
    ]
    return "\n".join(lines) + "\n"


def stereo_yaml(result: StereoCalibrationResult, cam: TrackingCameraConfig, spec: BoardSpec, gates: Gates,
                frames: int, source: str) -> str:
    """The left eye's `intrinsics:` block and the `stereo:` block (StereoConfig's fields), with figures."""
    w, h = result.eye_size
    when = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    lines = [
        f"# dexwild calibrate: {cam.name}, stereo side by side at {2 * w}x{h} (2 eyes of {w}x{h}), {when}",
        f"# input: {source} ({frames} frames looked at)",
        f"# board: {spec.describe()}",
        *_fit_comments(result.left, gates, "left eye"),
        *_fit_comments(result.right, gates, "right eye"),
        f"# stereo: RMS reprojection error {result.rms_px:.3f} px over {result.views} frames seen by both eyes"
        + (f" ({result.dropped_outliers} outlier frames dropped)" if result.dropped_outliers else ""),
        (f"# stereo: baseline {result.baseline_m * 1000:.2f} mm, eyes rotated {result.rotation_deg:.2f} deg from "
         f"each other; rectified vertical error {result.vertical_rms_px:.3f} px RMS"),
        "# distortion: OpenCV plumb_bob k1 k2 p1 p2 k3; rotation: Rodrigues vector (radians) and translation",
        "# (metres) of the right eye from the left: x_right = R(rotation) @ x_left + translation",
        f"# Paste both blocks below under the device `{cam.name}` in the rig YAML, indented to its other",
        "# fields (replacing any intrinsics: and stereo: there; a stereo calibration_file would override",
        "# these numbers). Valid at this resolution only.",
        *_intrinsics_lines("intrinsics", result.left),
        "stereo:",
        "  layout: side_by_side",
        *_intrinsics_lines("right_intrinsics", result.right, "  "),
        f"  rotation: [{', '.join(_num(float(v), 8) for v in result.rotation_vector)}]",
        f"  translation: [{', '.join(_num(float(v), 7) for v in result.T)}]",
    ]
    return "\n".join(lines) + "\n"


def _write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def main(args: argparse.Namespace) -> int:
    spec = board_spec(args)
    if args.board_image:
        if not args.dpi or not math.isfinite(args.dpi) or not 50 <= args.dpi <= 2400:
            raise UsageError(f"--dpi must be between 50 and 2400, got {args.dpi}")
        if not cv2.imwrite(args.board_image, board_image(spec, args.dpi)):
            raise UsageError(f"{args.board_image}: cannot write the image there (a .png name?)")
        print(f"wrote {args.board_image}: {spec.describe()}; print it at {args.dpi:g} dpi, no scaling, then "
              "measure a square and give --square")
        if not args.input:
            return 0
    missing = [f"--{n}" for n in ("config", "camera", "input") if not getattr(args, n)]
    if missing:
        raise UsageError(f"calibrate needs {' '.join(missing)}")
    if args.every is not None and args.every < 1:
        raise UsageError(f"--every must be at least 1, got {args.every}")
    if not (args.max_rms > 0 and math.isfinite(args.max_rms)) or args.min_views < 4:
        raise UsageError("--max-rms must be above 0 and --min-views at least 4")
    gates = Gates(max_rms_px=args.max_rms, min_views=args.min_views)
    cam = find_camera(load_rig_config(Path(args.config)), args.camera)
    if is_stereo(cam) and cam.resolution[0] % 2:
        raise UsageError(f"{cam.name} has stereo (side by side) but an odd width {cam.resolution[0]}: its "
                         "resolution is the whole frame, both eyes, twice one eye's width")
    frames, video = read_frames(args.input, camera_topic(cam))
    every = args.every or (DEFAULT_EVERY_VIDEO if video else 1)
    out = Path(args.out) if args.out else Path(f"{cam.name}-intrinsics.yaml")
    try:
        if is_stereo(cam):
            return _main_stereo(cam, frames, every, spec, gates, out, args.input)
        detections, looked = detect_all(frames, BoardDetector(spec), every, cam.resolution, cam.name)
        result = calibrate_view(detections, spec, tuple(cam.resolution), gates, frames=looked)
    except CalibrationRefused as e:
        print(f"dexwild: error: {cam.name}: calibration refused: {e}", file=sys.stderr)
        return 1
    _write(out, intrinsics_yaml(result, cam, spec, gates, looked, args.input))
    print(f"wrote {out}: {cam.name} fx {result.fx:.2f} fy {result.fy:.2f} cx {result.cx:.2f} cy {result.cy:.2f}, "
          f"RMS {result.rms_px:.3f} px over {result.views} views, coverage {result.coverage:.0%}")
    return 0


def _main_stereo(cam: TrackingCameraConfig, frames: Iterator[np.ndarray], every: int, spec: BoardSpec,
                 gates: Gates, out: Path, source: str) -> int:
    left, right, looked = detect_all_stereo(frames, BoardDetector(spec), every, cam.resolution, cam.name)
    eye = (cam.resolution[0] // 2, cam.resolution[1])
    result = calibrate_stereo(left, right, spec, eye, gates, StereoGates(max_rms_px=gates.max_rms_px), frames=looked)
    _write(out, stereo_yaml(result, cam, spec, gates, looked, source))
    print(f"wrote {out}: {cam.name} stereo: left fx {result.left.fx:.2f} fy {result.left.fy:.2f} RMS "
          f"{result.left.rms_px:.3f} px, right fx {result.right.fx:.2f} fy {result.right.fy:.2f} RMS "
          f"{result.right.rms_px:.3f} px, baseline {result.baseline_m * 1000:.2f} mm, stereo RMS "
          f"{result.rms_px:.3f} px over {result.views} frames, vertical error {result.vertical_rms_px:.3f} px")
    return 0
