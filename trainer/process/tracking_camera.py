"""The tracking camera as the tracker sees it: sensor intrinsics and how the camera is mounted
(CameraModel), or a side-by-side stereo pair (StereoCameraModel: one CameraModel per eye and the
pair's extrinsics). `camera_from_reader` reads whichever an episode holds."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from contract.samples import CameraIntrinsics
from contract import topics as T
from contract.reader import EpisodeReader
from contract.stereo import StereoError, extrinsics
from trainer.process.tracking_config import TrackingError


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of the unrotated sensor and how the camera is mounted.

    Frames arrive as mounted: the upright (sensor) image turned clockwise by `rotation` degrees
    (devices.sim.mounted). K, D, width and height are the sensor's.
    """

    K: np.ndarray
    D: np.ndarray
    width: int
    height: int
    rotation: int = 0

    def __post_init__(self) -> None:
        if self.rotation not in (0, 90, 180, 270):
            raise TrackingError(f"camera rotation must be 0, 90, 180 or 270, got {self.rotation!r}")
        object.__setattr__(self, "K", np.asarray(self.K, np.float64).reshape(3, 3))
        object.__setattr__(self, "D", np.asarray(self.D, np.float64).ravel())

    @classmethod
    def from_intrinsics(cls, intr: CameraIntrinsics, rotation: int = 0) -> CameraModel:
        return cls(intr.K, np.asarray(intr.D, float), int(intr.width), int(intr.height), int(rotation))

    @classmethod
    def from_reader(cls, reader: EpisodeReader) -> CameraModel | StereoCameraModel:
        """From the episode: /tracking/calibration and the tracking camera's `rotation` metadata; a
        StereoCameraModel when the file also has /tracking/calibration_right (camera_from_reader)."""
        return camera_from_reader(reader)

    @classmethod
    def from_episode(cls, calibration: object, devices: dict[str, dict],
                     right: object = None) -> CameraModel | StereoCameraModel:
        """From an episode's /tracking/calibration payload (None if it has none) and its device
        metadata (EpisodeMeta.devices), for a caller that reads the episode's messages itself.
        right: the /tracking/calibration_right payload of a stereo camera (None: mono)."""
        if not isinstance(calibration, CameraIntrinsics):
            raise TrackingError(f"no {T.TRACKING_CALIBRATION} in the episode")
        cams = [d for d in devices.values() if d.get("kind") == "tracking_camera"]
        rotation = int(cams[0].get("rotation", 0) or 0) if cams else 0  # a foreign file may omit it
        if right is not None:
            return StereoCameraModel.from_calibrations(calibration, right, rotation)
        return cls.from_intrinsics(calibration, rotation)

    @property
    def delivered_size(self) -> tuple[int, int]:
        """(width, height) of the frames as they arrive."""
        return (self.height, self.width) if self.rotation in (90, 270) else (self.width, self.height)

    def to_sensor(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) in the delivered frame -> the sensor image."""
        x, y = uv[..., 0], uv[..., 1]
        w, h = self.width - 1, self.height - 1
        if self.rotation == 90:
            x, y = y, h - x
        elif self.rotation == 180:
            x, y = w - x, h - y
        elif self.rotation == 270:
            x, y = w - y, x
        return np.stack([x, y], axis=-1)

    def to_delivered(self, uv: np.ndarray) -> np.ndarray:
        """Pixel coordinates (..., 2) in the sensor image -> the delivered frame."""
        x, y = uv[..., 0], uv[..., 1]
        w, h = self.width - 1, self.height - 1
        if self.rotation == 90:
            x, y = h - y, x
        elif self.rotation == 180:
            x, y = w - x, h - y
        elif self.rotation == 270:
            x, y = y, w - x
        return np.stack([x, y], axis=-1)

    def project(self, pts: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Object points (n, 3) under pose (R, t) -> sensor pixels (n, 2), distortion included."""
        rvec, _ = cv2.Rodrigues(np.asarray(R, np.float64))
        uv, _ = cv2.projectPoints(np.asarray(pts, np.float64), rvec, np.asarray(t, np.float64), self.K, self.D)
        return uv.reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class StereoCameraModel:
    """A stereo camera delivering both eyes side by side (left|right) in one frame of 2 width x height.

    left, right: each eye's unrotated CameraModel (its K and D, unrectified: the tracker works on the
    raw halves); R_rl, t_rl: x_right = R_rl @ x_left + t_rl (metres). Poses are in the left eye's
    frame. Only an unrotated mounting is supported (a turned side-by-side frame would interleave
    the eyes differently, and no stereo camera we know of is mounted so).
    """

    left: CameraModel
    right: CameraModel
    R_rl: np.ndarray
    t_rl: np.ndarray

    def __post_init__(self) -> None:
        if self.left.rotation or self.right.rotation:
            raise TrackingError(f"a stereo tracking camera must be mounted unrotated (rotation 0), got "
                                f"{self.left.rotation or self.right.rotation}: set rotation: 0 in the rig config")
        if (self.left.width, self.left.height) != (self.right.width, self.right.height):
            raise TrackingError(f"the stereo eyes differ in size ({self.left.width}x{self.left.height} left, "
                                f"{self.right.width}x{self.right.height} right): side-by-side frames need equal eyes")
        R = np.asarray(self.R_rl, np.float64).reshape(3, 3)
        t = np.asarray(self.t_rl, np.float64).ravel()
        if t.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(t).all()) or np.linalg.norm(t) <= 0:
            raise TrackingError("the stereo extrinsics need a finite rotation and a non-zero baseline")
        if abs(np.linalg.det(R) - 1.0) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
            raise TrackingError("the stereo extrinsics' R_rl is not a rotation")
        object.__setattr__(self, "R_rl", R)
        object.__setattr__(self, "t_rl", t)

    @classmethod
    def from_calibrations(cls, left: CameraIntrinsics, right: object, rotation: int = 0) -> StereoCameraModel:
        """From the two eyes' calibration messages (extrinsics from their R and P, contract.stereo)."""
        if not isinstance(right, CameraIntrinsics):
            raise TrackingError(f"{T.TRACKING_CALIBRATION_RIGHT} holds no camera calibration")
        try:
            R_rl, t_rl = extrinsics(left, right)
        except StereoError as e:
            raise TrackingError(f"the stereo calibration is unusable: {e}; re-record it with the camera's "
                                f"factory calibration (devices: stereo.calibration_file)") from None
        eyes = (CameraModel.from_intrinsics(left, rotation), CameraModel.from_intrinsics(right, rotation))
        return cls(*eyes, R_rl, t_rl)

    @property
    def rotation(self) -> int:
        return 0

    @property
    def eye_size(self) -> tuple[int, int]:
        """(width, height) of one eye, the half of a delivered frame."""
        return self.left.width, self.left.height

    @property
    def delivered_size(self) -> tuple[int, int]:
        """(width, height) of the side-by-side frames as they arrive."""
        return 2 * self.left.width, self.left.height

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.t_rl))

    def to_right(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A pose (object -> left eye) as object -> right eye."""
        return self.R_rl @ R, self.R_rl @ np.asarray(t, np.float64) + self.t_rl

    def to_left(self, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A pose (object -> right eye) as object -> left eye."""
        return self.R_rl.T @ R, self.R_rl.T @ (np.asarray(t, np.float64) - self.t_rl)


def camera_from_reader(reader: EpisodeReader) -> CameraModel | StereoCameraModel:
    """The episode's tracking camera: stereo when the file has /tracking/calibration_right (its frames
    are then left|right side by side), else mono exactly as CameraModel.from_episode."""
    wanted = [T.TRACKING_CALIBRATION]
    if reader.topic_counts().get(T.TRACKING_CALIBRATION_RIGHT, 0) > 0:
        wanted.append(T.TRACKING_CALIBRATION_RIGHT)
    first: dict[str, object] = {}
    for m in reader.messages(wanted):  # latched: written first, so this stops early
        first.setdefault(m.topic, m.payload)
        if len(first) == len(wanted):
            break
    return CameraModel.from_episode(first.get(T.TRACKING_CALIBRATION), reader.meta.devices,
                                    first.get(T.TRACKING_CALIBRATION_RIGHT))
