"""Camera intrinsics from a recorded ChArUco board sequence: detect, calibrate, judge.

Pure functions on images (numpy arrays) and corner lists; reading files and writing the YAML is the
command's job (app/calibrate.py, docs/devices/calibration.md). One *view* is one camera image: a
whole frame for a mono camera. A side-by-side stereo camera (the ZED Mini delivers left|right at
2560x720) is two views per frame: `side_by_side_halves` cuts them, each half calibrates on its own
with `calibrate_view` (the same gates), and devices/stereo_calibrate.py then fits the pair.

OpenCV >= 4.7 API (CharucoBoard, CharucoDetector, board.matchImagePoints, calibrateCameraExtended);
calibrateCameraCharuco is gone in OpenCV 5.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable

import cv2
import numpy as np

DEFAULT_DICTIONARY = "DICT_5X5_100"


class CalibrationRefused(ValueError):
    """The sequence cannot give trustworthy intrinsics; the message is one line saying what to do."""


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board as printed. The default fits an A4 sheet (250 x 175 mm): measure the printed
    square with a ruler and give the measured size, since printers scale."""

    squares_x: int = 10
    squares_y: int = 7
    square_m: float = 0.025
    marker_m: float = 0.018
    dictionary: str = DEFAULT_DICTIONARY
    legacy_pattern: bool = False  # boards from OpenCV < 4.6 or calib.io with an even row count

    def validate(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise ValueError(f"board needs at least 3 x 3 squares, got {self.squares_x} x {self.squares_y}")
        if not (0 < self.marker_m < self.square_m <= 1.0):
            raise ValueError(f"marker size {self.marker_m} m must be above 0 and below the square size "
                             f"{self.square_m} m (at most 1 m)")
        names = dictionary_names()
        if self.dictionary not in names:
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r}; one of: {', '.join(names)}")
        markers = self.squares_x * self.squares_y // 2
        size = int(self.dictionary.rsplit("_", 1)[-1]) if self.dictionary.rsplit("_", 1)[-1].isdigit() else None
        if size is not None and markers > size:
            raise ValueError(f"a {self.squares_x} x {self.squares_y} board needs {markers} markers, "
                             f"{self.dictionary} has {size}")

    def describe(self) -> str:
        legacy = ", legacy pattern" if self.legacy_pattern else ""
        return (f"ChArUco {self.squares_x}x{self.squares_y} squares, square {self.square_m:g} m, "
                f"marker {self.marker_m:g} m, {self.dictionary}{legacy}")


def dictionary_names() -> list[str]:
    return sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n)


def make_board(spec: BoardSpec) -> cv2.aruco.CharucoBoard:
    spec.validate()
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
    board = cv2.aruco.CharucoBoard((spec.squares_x, spec.squares_y), spec.square_m, spec.marker_m, dictionary)
    board.setLegacyPattern(spec.legacy_pattern)
    return board


def board_image(spec: BoardSpec, dpi: float = 300.0, margin_m: float = 0.005) -> np.ndarray:
    """The board to print at `dpi` (grey, uint8), its squares exactly square_m at that resolution."""
    px_per_m = dpi / 0.0254
    size = (round(spec.squares_x * spec.square_m * px_per_m), round(spec.squares_y * spec.square_m * px_per_m))
    margin = round(margin_m * px_per_m)
    img = make_board(spec).generateImage(size, marginSize=0)
    return cv2.copyMakeBorder(img, margin, margin, margin, margin, cv2.BORDER_CONSTANT, value=255)


def side_by_side_halves(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The left and right views of a side-by-side stereo frame (ZED Mini: 2560x720 -> 2 x 1280x720)."""
    width = image.shape[1]
    if width % 2:
        raise ValueError(f"a side-by-side frame has an even width, got {width}")
    return image[:, : width // 2], image[:, width // 2:]


# ---- detection -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Detection:
    """The ChArUco corners found in one view: board points (N, 3) in metres and image points (N, 2)."""

    index: int  # the view's position in the input (frame number)
    ids: np.ndarray  # (N,) ChArUco corner ids
    object_points: np.ndarray  # (N, 3) float32
    image_points: np.ndarray  # (N, 2) float32
    markers: int  # ArUco markers found (corners need at least two neighbouring markers)

    @property
    def corners(self) -> int:
        return len(self.ids)


class BoardDetector:
    """Finds the board's ChArUco corners in grey or colour images of one size."""

    def __init__(self, spec: BoardSpec) -> None:
        self.spec = spec
        self.board = make_board(spec)
        self._detector = cv2.aruco.CharucoDetector(self.board)

    def detect(self, image: np.ndarray, index: int = 0) -> Detection:
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        corners, ids, _marker_corners, marker_ids = self._detector.detectBoard(grey)
        markers = 0 if marker_ids is None else len(marker_ids)
        if ids is None or len(ids) == 0:
            empty = np.zeros((0, 3), np.float32)
            return Detection(index, np.zeros(0, np.int32), empty, empty[:, :2], markers)
        obj, img = self.board.matchImagePoints(corners, ids)
        return Detection(index, ids.reshape(-1).astype(np.int32), obj.reshape(-1, 3).astype(np.float32),
                         img.reshape(-1, 2).astype(np.float32), markers)


# ---- calibration and its gates ---------------------------------------------------------------
@dataclass(frozen=True)
class Gates:
    """When a sequence is refused. The defaults are what a usable tracking-camera calibration needs."""

    min_views: int = 15  # views with at least min_corners corners
    min_corners: int = 8  # per view; fewer make the view's pose unstable (and collinear ones useless)
    grid: int = 4  # coverage is counted on a grid x grid split of the image
    min_coverage: float = 0.6  # share of grid cells holding a detected corner
    tilt_deg: float = 20.0  # a view counts as tilted beyond this angle between board normal and optical axis
    min_tilted: int = 3  # without tilted views the focal length and distance trade off
    max_rms_px: float = 1.0  # overall RMS reprojection error
    max_focal_std: float = 0.01  # standard deviation of fx and fy, relative
    max_views: int = 80  # more usable views are thinned evenly (near-duplicates from a video add nothing)
    outlier_factor: float = 3.0  # a view whose error is above this x the median (and 0.5 px) is dropped once


@dataclass
class CalibrationResult:
    image_size: tuple[int, int]  # (width, height)
    camera_matrix: np.ndarray  # (3, 3)
    distortion: np.ndarray  # (5,) k1 k2 p1 p2 k3 (OpenCV plumb_bob)
    rms_px: float
    std_intrinsics: np.ndarray  # fx fy cx cy k1 k2 p1 p2 k3 standard deviations
    views: int  # views used in the final calibration
    dropped_outliers: int
    coverage: float  # share of grid cells with a corner
    tilts_deg: list[float] = field(default_factory=list)  # per used view
    per_view_rms_px: list[float] = field(default_factory=list)

    @property
    def fx(self) -> float:
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        return float(self.camera_matrix[1, 1])

    @property
    def cx(self) -> float:
        return float(self.camera_matrix[0, 2])

    @property
    def cy(self) -> float:
        return float(self.camera_matrix[1, 2])

    @property
    def focal_std(self) -> float:
        """The larger relative standard deviation of fx and fy."""
        return max(float(self.std_intrinsics[0]) / self.fx, float(self.std_intrinsics[1]) / self.fy)


def coverage(detections: Iterable[Detection], image_size: tuple[int, int], grid: int) -> tuple[float, np.ndarray]:
    """Share of the grid x grid image cells that hold at least one detected corner, and the cell counts."""
    width, height = image_size
    counts = np.zeros((grid, grid), np.int64)
    for d in detections:
        if d.corners:
            col = np.clip((d.image_points[:, 0] * grid / width).astype(int), 0, grid - 1)
            row = np.clip((d.image_points[:, 1] * grid / height).astype(int), 0, grid - 1)
            np.add.at(counts, (row, col), 1)
    return float(np.count_nonzero(counts)) / counts.size, counts


def tilt_deg(rvec: np.ndarray) -> float:
    """Angle between the board's normal and the camera's optical axis (0: the board faces the camera)."""
    rotation, _ = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3))
    return math.degrees(math.acos(min(1.0, abs(float(rotation[2, 2])))))


def _empty_cells(counts: np.ndarray) -> str:
    rows, cols = counts.shape
    names = {(0, 0): "top left", (0, cols - 1): "top right", (rows - 1, 0): "bottom left",
             (rows - 1, cols - 1): "bottom right"}
    empty = [names[c] for c in names if counts[c] == 0]
    return f" (empty: {', '.join(empty)} corner{'s' if len(empty) > 1 else ''})" if empty else ""


def check_views(detections: list[Detection], spec: BoardSpec, image_size: tuple[int, int], gates: Gates,
                frames: int | None = None) -> list[Detection]:
    """The views good enough to calibrate on, or CalibrationRefused (no board, too few views, coverage)."""
    frames = len(detections) if frames is None else frames
    if not any(d.corners for d in detections):
        markers = max((d.markers for d in detections), default=0)
        if markers:
            raise CalibrationRefused(
                f"ArUco markers found but no ChArUco corners in {frames} frames: the board is not "
                f"{spec.describe()} (check --squares-x/--squares-y, or --legacy-pattern for an old or calib.io board)")
        raise CalibrationRefused(f"no ChArUco board found in {frames} frames: show the printed {spec.describe()} "
                                 "(or give its --dictionary and sizes), well lit and in focus")
    usable = [d for d in detections if d.corners >= gates.min_corners]
    if len(usable) < gates.min_views:
        raise CalibrationRefused(
            f"only {len(usable)} views with >= {gates.min_corners} corners (of {frames} frames), need "
            f"{gates.min_views}: record more views, the board closer and whole in view")
    share, counts = coverage(usable, image_size, gates.grid)
    if share < gates.min_coverage:
        raise CalibrationRefused(
            f"the corners cover {share:.0%} of the image ({np.count_nonzero(counts)} of {counts.size} cells), need "
            f"{gates.min_coverage:.0%}: move the board into the edges and corners of the image{_empty_cells(counts)}")
    if len(usable) > gates.max_views:
        picks = np.linspace(0, len(usable) - 1, gates.max_views).round().astype(int)
        usable = [usable[i] for i in sorted(set(picks.tolist()))]
    return usable


def _calibrate(views: list[Detection], image_size: tuple[int, int]) -> tuple:
    obj = [v.object_points.reshape(-1, 1, 3) for v in views]
    img = [v.image_points.reshape(-1, 1, 2) for v in views]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    try:
        return cv2.calibrateCameraExtended(obj, img, image_size, None, None, criteria=criteria)
    except cv2.error as e:  # a degenerate set (e.g. all views parallel) can make OpenCV give up
        reason = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise CalibrationRefused(f"calibration did not converge ({reason}): record views tilted more than "
                                 "20 deg towards each side, at several distances") from None


def calibrate_view(detections: list[Detection], spec: BoardSpec, image_size: tuple[int, int],
                   gates: Gates = Gates(), frames: int | None = None) -> CalibrationResult:
    """Intrinsics of one camera view (a mono camera, or one half of a stereo pair) from its detections,
    or CalibrationRefused with a one-line reason. `frames`: how many frames were read (for messages)."""
    views = check_views(detections, spec, image_size, gates, frames)
    rms, K, D, rvecs, _t, std_in, _std_ex, per_view = _calibrate(views, image_size)
    per_view = np.asarray(per_view, np.float64).reshape(-1)
    # One pass of outlier rejection: a motion-blurred or misdetected frame pulls the whole fit.
    limit = max(gates.outlier_factor * float(np.median(per_view)), 0.5)
    keep = [v for v, e in zip(views, per_view) if e <= limit]
    dropped = len(views) - len(keep)
    if dropped and len(keep) >= gates.min_views:
        views = keep
        rms, K, D, rvecs, _t, std_in, _std_ex, per_view = _calibrate(views, image_size)
        per_view = np.asarray(per_view, np.float64).reshape(-1)
    else:
        dropped = 0
    share, _ = coverage(views, image_size, gates.grid)
    result = CalibrationResult(
        image_size=tuple(image_size), camera_matrix=np.asarray(K, np.float64),
        distortion=np.asarray(D, np.float64).reshape(-1)[:5], rms_px=float(rms),
        std_intrinsics=np.asarray(std_in, np.float64).reshape(-1), views=len(views), dropped_outliers=dropped,
        coverage=share, tilts_deg=[tilt_deg(r) for r in rvecs], per_view_rms_px=per_view.tolist())
    check_result(result, gates)
    return result


def check_result(result: CalibrationResult, gates: Gates) -> None:
    """CalibrationRefused when the fit itself is poor: no tilted views, RMS error, focal uncertainty."""
    tilted = sum(t > gates.tilt_deg for t in result.tilts_deg)
    if tilted < gates.min_tilted:
        raise CalibrationRefused(
            f"only {tilted} views tilted more than {gates.tilt_deg:g} deg (max {max(result.tilts_deg):.0f} deg), need "
            f"{gates.min_tilted}: tilt the board 30-45 deg left, right, up and down")
    if not result.rms_px <= gates.max_rms_px:
        raise CalibrationRefused(
            f"RMS reprojection error {result.rms_px:.2f} px is above {gates.max_rms_px:g} px: hold the board still "
            "(or use a shorter exposure), keep it flat and in focus, and check its --square/--marker sizes")
    if not result.focal_std <= gates.max_focal_std:
        raise CalibrationRefused(
            f"the focal length is uncertain by {result.focal_std:.1%} (above {gates.max_focal_std:.0%}): record "
            "more views, tilted and at several distances, filling the image")
