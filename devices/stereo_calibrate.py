"""A side-by-side stereo camera's calibration from a ChArUco sequence: both eyes, then the pair.

Each frame holds both eyes (left|right, e.g. a ZED Mini at 2560x720); `detect_pair` finds the board
in both halves. Each eye is first calibrated on its own with the mono gates (devices/calibration.py),
then `calibrate_stereo` keeps the frames where both halves see the board, pairs the ChArUco corners
seen in both (same ids = same board points), and runs cv2.stereoCalibrate with both eyes'
intrinsics fixed (CALIB_FIX_INTRINSIC: each eye's own sequence pins them better than the shared
views would) for the pair's extrinsics x_right = R @ x_left + T (metres, the board's units). Gates
(StereoGates) refuse, in one line, a pair that is not a sound stereo camera.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from contract.samples import CameraIntrinsics
from contract.stereo import stereo_calibrations
from devices.calibration import (
    BoardDetector,
    BoardSpec,
    CalibrationRefused,
    CalibrationResult,
    Detection,
    Gates,
    calibrate_view,
    side_by_side_halves,
)


@dataclass(frozen=True)
class StereoGates:
    """When a stereo pair is refused (on top of each eye's own Gates)."""

    min_common_views: int = 10  # frames whose both halves show >= min_corners of the same corners
    max_rms_px: float = 1.0  # stereoCalibrate's RMS reprojection error (both eyes' points)
    min_baseline_m: float = 0.01  # below: not two cameras apart (or the board sizes are wrong)
    max_baseline_m: float = 1.0
    max_rotation_deg: float = 10.0  # a stereo camera's eyes look the same way; more: mis-assembled
    max_baseline_tilt_deg: float = 20.0  # the right eye lies to the right of the left, roughly level
    max_vertical_px: float = 0.5  # RMS row mismatch of matched corners after rectification


@dataclass
class StereoCalibrationResult:
    left: CalibrationResult
    right: CalibrationResult
    R: np.ndarray  # (3, 3) right eye from left eye: x_right = R @ x_left + T
    T: np.ndarray  # (3,) metres
    rms_px: float  # stereo RMS reprojection error
    vertical_rms_px: float  # RMS vertical disparity of matched corners after rectification
    views: int  # frames used for the extrinsics
    dropped_outliers: int = 0

    @property
    def eye_size(self) -> tuple[int, int]:
        return self.left.image_size

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def rotation_vector(self) -> np.ndarray:
        """R as a Rodrigues vector (radians): StereoConfig.rotation."""
        return cv2.Rodrigues(np.asarray(self.R, np.float64))[0].reshape(3)

    @property
    def rotation_deg(self) -> float:
        return math.degrees(float(np.linalg.norm(self.rotation_vector)))

    def calibrations(self) -> tuple[CameraIntrinsics, CameraIntrinsics]:
        """Both eyes' calibration messages (with R, P), as an episode stores them."""
        return stereo_calibrations(self.eye_size, self.left.camera_matrix, self.left.distortion,
                                   self.right.camera_matrix, self.right.distortion, self.R, self.T)


def detect_pair(detector: BoardDetector, frame: np.ndarray, index: int = 0) -> tuple[Detection, Detection]:
    """The board's corners in the left and the right half of a side-by-side frame."""
    left, right = side_by_side_halves(frame)
    return detector.detect(left, index), detector.detect(right, index)


def common_corners(left: Detection, right: Detection) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The board points seen in both halves, and their image points in each (ids in ascending order)."""
    _ids, li, ri = np.intersect1d(left.ids, right.ids, assume_unique=True, return_indices=True)
    return left.object_points[li], left.image_points[li], right.image_points[ri]


def _stereo_fit(views: list[tuple[np.ndarray, np.ndarray, np.ndarray]], left: CalibrationResult,
                right: CalibrationResult) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    obj = [o.reshape(-1, 1, 3) for o, _, _ in views]
    img_l = [a.reshape(-1, 1, 2) for _, a, _ in views]
    img_r = [b.reshape(-1, 1, 2) for _, _, b in views]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)
    try:
        out = cv2.stereoCalibrateExtended(obj, img_l, img_r, left.camera_matrix, left.distortion,
                                          right.camera_matrix, right.distortion, left.image_size, None, None,
                                          flags=cv2.CALIB_FIX_INTRINSIC, criteria=criteria)
    except cv2.error as e:
        reason = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise CalibrationRefused(f"stereo calibration did not converge ({reason}): record the board whole in "
                                 "both halves, at several distances and tilts") from None
    rms, R, T, per_view = out[0], out[5], out[6], out[-1]
    per_view = np.asarray(per_view, np.float64).reshape(len(views), -1).max(axis=1)  # the worse eye
    return float(rms), np.asarray(R, np.float64), np.asarray(T, np.float64).reshape(3), per_view


def vertical_error_px(views: list[tuple[np.ndarray, np.ndarray, np.ndarray]], left: CameraIntrinsics,
                      right: CameraIntrinsics) -> float:
    """RMS difference in rows of matched corners once both eyes are rectified: what a stereo matcher
    searching along rows would be off by."""
    dy = []
    for _, a, b in views:
        ya = cv2.undistortPoints(a.reshape(-1, 1, 2), left.K, np.asarray(left.D), R=left.R, P=left.P)[:, 0, 1]
        yb = cv2.undistortPoints(b.reshape(-1, 1, 2), right.K, np.asarray(right.D), R=right.R, P=right.P)[:, 0, 1]
        dy.append(ya - yb)
    return float(np.sqrt(np.mean(np.concatenate(dy) ** 2)))


def _eye(name: str, detections: list[Detection], spec: BoardSpec, size: tuple[int, int], gates: Gates,
         frames: int | None) -> CalibrationResult:
    try:
        return calibrate_view(detections, spec, size, gates, frames)
    except CalibrationRefused as e:
        raise CalibrationRefused(f"{name} eye: {e}") from None


def calibrate_stereo(left: list[Detection], right: list[Detection], spec: BoardSpec, eye_size: tuple[int, int],
                     gates: Gates = Gates(), stereo: StereoGates = StereoGates(),
                     frames: int | None = None) -> StereoCalibrationResult:
    """Both eyes' intrinsics and the pair's extrinsics from per-frame detections in the left and right
    halves (the same frames, in order), or CalibrationRefused with a one-line reason."""
    if len(left) != len(right):
        raise ValueError(f"{len(left)} left and {len(right)} right detections: give one of each per frame")
    mono_l = _eye("left", left, spec, eye_size, gates, frames)
    mono_r = _eye("right", right, spec, eye_size, gates, frames)
    views = []
    for a, b in zip(left, right):
        if a.corners >= gates.min_corners and b.corners >= gates.min_corners:
            common = common_corners(a, b)
            if len(common[0]) >= gates.min_corners:
                views.append(common)
    if len(views) < stereo.min_common_views:
        raise CalibrationRefused(
            f"only {len(views)} frames show >= {gates.min_corners} of the same corners in both halves, need "
            f"{stereo.min_common_views}: hold the board where both eyes see it whole (further away than 0.3 m)")
    if len(views) > gates.max_views:
        picks = np.linspace(0, len(views) - 1, gates.max_views).round().astype(int)
        views = [views[i] for i in sorted(set(picks.tolist()))]
    rms, R, T, per_view = _stereo_fit(views, mono_l, mono_r)
    # One pass of outlier rejection, as for one eye: a frame whose halves moved apart (motion blur).
    limit = max(gates.outlier_factor * float(np.median(per_view)), 0.5)
    keep = [v for v, e in zip(views, per_view) if e <= limit]
    dropped = len(views) - len(keep)
    if dropped and len(keep) >= stereo.min_common_views:
        views = keep
        rms, R, T, _ = _stereo_fit(views, mono_l, mono_r)
    else:
        dropped = 0
    result = StereoCalibrationResult(mono_l, mono_r, R, T, rms, math.nan, len(views), dropped)
    check_stereo(result, stereo)
    result.vertical_rms_px = vertical_error_px(views, *result.calibrations())
    if not result.vertical_rms_px <= stereo.max_vertical_px:
        raise CalibrationRefused(
            f"after rectification matched corners are {result.vertical_rms_px:.2f} px apart vertically (RMS), above "
            f"{stereo.max_vertical_px:g} px: the halves do not match (frames of the two eyes not taken together, or "
            "a half scaled or shifted); record again holding the board still for each view")
    return result


def check_stereo(result: StereoCalibrationResult, stereo: StereoGates) -> None:
    """CalibrationRefused when the pair's fit or geometry is not a stereo camera's."""
    if not result.rms_px <= stereo.max_rms_px:
        raise CalibrationRefused(
            f"stereo RMS reprojection error {result.rms_px:.2f} px is above {stereo.max_rms_px:g} px: the two halves "
            "disagree on the board; hold the board still for each view (both eyes must see the same instant)")
    baseline = result.baseline_m
    if not stereo.min_baseline_m <= baseline <= stereo.max_baseline_m:
        raise CalibrationRefused(
            f"the baseline between the eyes is {baseline * 1000:.1f} mm, outside {stereo.min_baseline_m * 1000:g} "
            f"mm .. {stereo.max_baseline_m * 1000:g} mm: check --square/--marker (the baseline scales with them) "
            "and that the camera is a stereo camera")
    if result.rotation_deg > stereo.max_rotation_deg:
        raise CalibrationRefused(
            f"the eyes are rotated {result.rotation_deg:.1f} deg from each other, above {stereo.max_rotation_deg:g} "
            "deg: not a stereo camera's two eyes (a mis-assembled camera, or halves of another layout)")
    # The right eye's centre in the left eye's frame: C = -R^T T; a side-by-side camera has it at +x.
    centre = -result.R.T @ result.T
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(centre[0]) / baseline))))
    if tilt > 90.0:
        raise CalibrationRefused(
            f"the right half's eye sits {abs(centre[0]) * 1000:.1f} mm left of the left half's eye: the halves are "
            "swapped (a right|left frame, or a camera upside down); a stereo frame must be left|right as mounted")
    if tilt > stereo.max_baseline_tilt_deg:
        raise CalibrationRefused(
            f"the line between the eyes is {tilt:.0f} deg off the horizontal, above {stereo.max_baseline_tilt_deg:g} "
            "deg: a side-by-side camera's eyes sit side by side; check the camera's layout")
