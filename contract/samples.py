"""Payload types that devices produce. The recorder's format module maps them to Foxglove schemas."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class JpegImage:
    """A JPEG frame as the camera delivered it (MJPG is passed through, never re-encoded)."""

    data: bytes
    frame_id: str


@dataclass(frozen=True)
class Pose:
    """A rigid pose: position in metres, orientation as a unit quaternion (x, y, z, w)."""

    position: np.ndarray  # (3,)
    orientation: np.ndarray  # (4,) xyzw
    frame_id: str


@dataclass(frozen=True)
class Skeleton:
    """Hand skeleton: N nodes (25 for the glove, see contract.skeleton) in the wrist frame, metres."""

    positions: np.ndarray  # (N, 3)
    orientations: np.ndarray  # (N, 4) xyzw
    frame_id: str


@dataclass(frozen=True)
class JointPositions:
    """Joint positions (radians) of a robot hand, with their names."""

    names: tuple[str, ...]
    positions: np.ndarray  # (J,)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a camera (plumb_bob distortion k1 k2 p1 p2 k3).

    R and P follow ROS sensor_msgs/CameraInfo (and foxglove.CameraCalibration): for one eye of a
    stereo pair, R is its rectification rotation and P its 3x4 projection in the rectified frame,
    with P[0, 3] = -fx' * baseline on the right eye (contract.stereo turns them back into the pair's
    extrinsics). None: a mono camera (written as R = I, P = [K | 0]).
    """

    width: int
    height: int
    K: np.ndarray  # (3, 3)
    D: tuple[float, ...]
    frame_id: str
    distortion_model: str = "plumb_bob"
    R: np.ndarray | None = None  # (3, 3) rectification rotation
    P: np.ndarray | None = None  # (3, 4) rectified projection


@dataclass(frozen=True)
class JsonRecord:
    """A small structured record (events, simulated truth flags), written as JSON."""

    data: dict[str, Any] = field(default_factory=dict)


Payload = JpegImage | Pose | Skeleton | JointPositions | CameraIntrinsics | JsonRecord
