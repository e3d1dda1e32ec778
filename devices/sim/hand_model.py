"""A simple kinematic hand for the simulated glove: the 25-node skeleton at a given grasp level.

Bone lengths are those of a mid-sized adult hand. Every finger flexes about its own lateral axis,
toward the palm (-z of the wrist frame, see devices.skeleton), with joint angles that grow linearly
with the grasp level; the thumb swings across the palm while it flexes. The model is built for the
right hand and mirrored for the left, as the skeleton contract defines.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from devices.sim.geometry import quat_from_matrix_batch, rot_x, rot_y, rot_z
from devices.skeleton import FINGERS, NUM_NODES, mirror

# Right hand, wrist frame, metres: metacarpal base, knuckle (MCP), phalanx lengths, splay (rad).
_FINGER_GEOMETRY = {
    "index": ((0.005, 0.018, 0.0), (0.090, 0.028, 0.0), (0.042, 0.025, 0.020), 0.10),
    "middle": ((0.005, 0.005, 0.0), (0.088, 0.006, 0.0), (0.046, 0.029, 0.021), 0.0),
    "ring": ((0.005, -0.008, 0.0), (0.082, -0.014, 0.0), (0.043, 0.028, 0.021), -0.08),
    "pinky": ((0.005, -0.020, 0.0), (0.073, -0.032, 0.0), (0.034, 0.020, 0.019), -0.18),
}
_THUMB_BASE = np.array([0.020, 0.022, -0.012])
_THUMB_LENGTHS = (0.045, 0.032, 0.026)  # metacarpal, proximal, distal

# Joint angles (rad) at grasp 0 and the extra at grasp 1: MCP, PIP, DIP.
_REST = (0.15, 0.15, 0.10)
_CLOSE = (1.25, 1.45, 1.00)


def _metacarpal_frame(base: np.ndarray, knuckle: np.ndarray) -> np.ndarray:
    x = (knuckle - base) / np.linalg.norm(knuckle - base)
    z = np.array([0.0, 0.0, 1.0]) - x[2] * x
    z /= np.linalg.norm(z)
    return np.column_stack([x, np.cross(z, x), z])


GRASP_STEPS = 1000  # the grasp level is quantised this finely (sub-0.1 mm at the fingertips) ...


def hand_skeleton(grasp: float, side: str = "right") -> tuple[np.ndarray, np.ndarray]:
    """Node positions (25, 3) in metres and orientations (25, 4) xyzw, in the `side` wrist frame.

    The arrays are shared and read-only (copy before changing them).
    """
    step = int(round(float(np.clip(grasp, 0.0, 1.0)) * GRASP_STEPS))
    return _skeleton(step, side)


@lru_cache(maxsize=4 * (GRASP_STEPS + 1))  # ... so that a 120 Hz glove mostly hits this cache
def _skeleton(step: int, side: str) -> tuple[np.ndarray, np.ndarray]:
    g = step / GRASP_STEPS
    pos = np.zeros((NUM_NODES, 3))
    rot = [np.eye(3)] * NUM_NODES
    for finger, (base, knuckle, lengths, splay) in _FINGER_GEOMETRY.items():
        nodes = FINGERS[finger]
        b, k = np.array(base), np.array(knuckle)
        r = _metacarpal_frame(b, k)
        pos[nodes[0]], rot[nodes[0]] = b, r
        p = k
        r = r @ rot_z(splay * (1.0 - 0.6 * g))  # fingers come together as they close
        for j, (node, length) in enumerate(zip(nodes[1:4], lengths)):
            r = r @ rot_y(_REST[j] + g * _CLOSE[j])  # +y rotation turns x toward -z: the palm
            pos[node], rot[node] = p, r
            p = p + r @ np.array([length, 0.0, 0.0])
        pos[nodes[4]], rot[nodes[4]] = p, r
    # Thumb: points along the side of the palm, rolled so that flexing curls it toward the palm.
    nodes = FINGERS["thumb"]
    r = rot_z(0.75 - 0.35 * g) @ rot_x(-0.9) @ rot_y(0.25 + 0.35 * g)
    p = _THUMB_BASE
    pos[nodes[0]], rot[nodes[0]] = p, r
    for j, (node, length) in enumerate(zip(nodes[1:], _THUMB_LENGTHS)):
        p = p + r @ np.array([length, 0.0, 0.0])
        if j < 2:
            r = r @ rot_y(0.1 + g * (0.6, 0.8)[j])
        pos[node], rot[node] = p, r
    quats = quat_from_matrix_batch(np.array(rot))
    if side == "left":
        pos, quats = mirror(pos, quats)
    pos.setflags(write=False)
    quats.setflags(write=False)
    return pos, quats


PALM_CENTRE = np.array([0.05, 0.0, -0.02])  # right-hand wrist frame: between the knuckles, palm side
