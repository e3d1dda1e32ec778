"""Renders a palm camera's view: the scene sliding past as the wrist moves, and the closing fingers.

Not a 3-D render: a seeded texture, larger than the frame, is rotated, zoomed and panned with the
wrist pose (cv2.warpAffine), and dark glove-coloured finger shapes reach in from the frame's edge
as the grasp closes. That is enough for palm images to change with the motion and the grasp, at
well under a millisecond per 320x240 frame.
"""
from __future__ import annotations

import cv2
import numpy as np

_GLOVE_BGR = (60, 48, 45)
_MIN_ZOOM = 0.8


def _fold(x: float, limit: float) -> float:
    """x folded into [-limit, limit] like a ball bouncing between two walls (continuous in x)."""
    period = 4.0 * limit
    u = (x + limit) % period
    return (u if u <= 2.0 * limit else period - u) - limit


def _texture(width: int, height: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng([seed & 0xFFFFFFFF, 0x9A1])
    coarse = rng.uniform(50, 210, (height // 24 + 2, width // 24 + 2, 3)).astype(np.float32)
    img = np.clip(cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)
    for _ in range(70):
        colour = tuple(int(c) for c in rng.uniform(30, 230, 3))
        if rng.random() < 0.5:
            centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            axes = (int(rng.uniform(6, 60)), int(rng.uniform(6, 60)))
            cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, colour, -1, cv2.LINE_AA)
        else:
            p0 = (int(rng.integers(0, width)), int(rng.integers(0, height)))
            p1 = (p0[0] + int(rng.integers(-150, 150)), p0[1] + int(rng.integers(-150, 150)))
            cv2.line(img, p0, p1, colour, int(rng.integers(2, 12)), cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), 1.2)


class PalmRenderer:
    """One palm camera's view; `from_right` says from which edge the fingers reach in."""

    def __init__(self, width: int, height: int, seed: int, from_right: bool) -> None:
        self.width, self.height = int(width), int(height)
        self.from_right = from_right
        self.texture = _texture(4 * self.width, 4 * self.height, seed)
        self.texture.setflags(write=False)
        # How far the view centre may pan and still see only texture at the widest zoom; keeping
        # inside it spares warpAffine a border mode (BORDER_REFLECT costs twice the warp).
        reach = 0.5 * float(np.hypot(self.width, self.height)) / _MIN_ZOOM + 2.0
        self._pan_limit = (self.texture.shape[1] / 2.0 - reach, self.texture.shape[0] / 2.0 - reach)

    def render(self, R: np.ndarray, p: np.ndarray, grasp: float) -> np.ndarray:
        """The frame (H, W, 3) BGR for a wrist pose (R, p) in the tracking-camera frame."""
        w, h = self.width, self.height
        roll = float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
        zoom = float(np.clip(0.9 / max(p[2], 0.2), _MIN_ZOOM, 2.5))  # nearer the scene, the larger it looks
        th, tw = self.texture.shape[:2]
        # Pan with the wrist's position, folded back and forth within the texture (a triangle wave).
        centre = (
            tw / 2.0 + _fold(900.0 * p[0], self._pan_limit[0]),
            th / 2.0 + _fold(900.0 * p[1], self._pan_limit[1]),
        )
        M = cv2.getRotationMatrix2D(centre, roll, zoom)
        M[:, 2] += (w / 2.0 - centre[0], h / 2.0 - centre[1])  # bring the pan centre to the frame centre
        frame = cv2.warpAffine(self.texture, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        g = float(np.clip(grasp, 0.0, 1.0))
        if g > 0.02:
            reach = g * 0.75 * w  # fingertips reach this far into the frame
            for k in range(4):
                y = int(h * (0.2 + 0.2 * k))
                x_edge = w + 20 if self.from_right else -20
                x_tip = w - reach if self.from_right else reach
                cx = int((x_edge + x_tip) / 2)
                axes = (max(1, int(abs(x_edge - x_tip) / 2)), max(4, int(h * 0.07)))
                cv2.ellipse(frame, (cx, y), axes, 8.0 * (k - 1.5), 0, 360, _GLOVE_BGR, -1, cv2.LINE_AA)
        return frame
