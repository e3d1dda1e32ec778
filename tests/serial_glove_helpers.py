"""What the serial glove tests share (tests/test_serial_glove_wire.py, tests/test_serial_glove.py):
glove frames in our framing that carry a real hand pose, each marked so that frames can be told apart."""
from __future__ import annotations

import numpy as np

from devices.serial_glove import TYPE_SKELETON, encode_skeleton_payload
from devices.serial_link import encode_frame
from devices.sim.hand_model import hand_skeleton


def skeleton(side: str = "right", marker: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A real hand pose; node 24's x and y carry `marker` exactly (dyadic float32) to tell frames apart."""
    pos, quat = hand_skeleton(0.4, side)
    pos = pos.copy()
    pos[24, 0], pos[24, 1] = (marker % 1024) / 2048, (marker // 1024 % 1024) / 2048
    return pos, quat


def marker_of(pos: np.ndarray) -> int:
    return int(round(pos[24, 0] * 2048)) + 1024 * int(round(pos[24, 1] * 2048))


def glove_frame(k: int, device_time_us: int, side: str = "right", seq: int | None = None) -> bytes:
    return encode_frame(TYPE_SKELETON, k if seq is None else seq, device_time_us,
                        encode_skeleton_payload(side, *skeleton(side, k)))
