"""Hand kinematics from a URDF: a small parser (xml.etree) and batched forward kinematics in numpy.

Only what retargeting needs: links, revolute/continuous/prismatic/fixed joints with origin xyz/rpy,
axis, limits and `<mimic>`. Visuals, collisions and inertias are ignored.

Joint vectors come in two sizes:
  * actuated ``q`` (N, J): one value per motor, in command order (devices/hands.py for our hands);
  * full ``u`` (N, M): one value per movable URDF joint (document order); mimic joints follow
    ``u = multiplier * u[driver] + offset``, so a coupled PIP/DIP pair moves together.

Frames: every fingertip and mid-joint frame (`<finger>_tip`, `<finger>_mid`) is reported in the
model's root link frame. Our own descriptions (trainer/hands/*.urdf) are rooted at `base`, a frame
that follows the glove's wrist-frame convention (see trainer/hands/build.py).
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

HANDS_DIR = Path(__file__).resolve().parent
FINGER_ORDER = ("thumb", "index", "middle", "ring", "pinky")


def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def transform(xyz: Sequence[float], rpy: Sequence[float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rpy_matrix(rpy)
    t[:3, 3] = xyz
    return t


@dataclass(frozen=True)
class UrdfJoint:
    name: str
    type: str  # revolute | continuous | prismatic | fixed
    parent: str
    child: str
    origin: np.ndarray  # (4, 4) parent link -> joint frame at zero
    axis: np.ndarray  # (3,) unit, in the joint frame
    lower: float
    upper: float
    mimic: tuple[str, float, float] | None  # (driver joint, multiplier, offset)

    @property
    def movable(self) -> bool:
        return self.type != "fixed"


def _floats(text: str | None, default: str) -> list[float]:
    return [float(v) for v in (text if text is not None else default).split()]


def parse_urdf(path: str | Path) -> tuple[str, list[UrdfJoint]]:
    """(root link, joints in parent-before-child order)."""
    robot = ET.parse(path).getroot()
    joints: list[UrdfJoint] = []
    for j in robot.findall("joint"):
        origin = j.find("origin")
        axis = j.find("axis")
        limit = j.find("limit")
        mimic = j.find("mimic")
        jtype = j.get("type", "fixed")
        a = np.array(_floats(axis.get("xyz") if axis is not None else None, "1 0 0"))
        lo, hi = -np.inf, np.inf
        if jtype in ("revolute", "prismatic") and limit is not None:
            lo, hi = float(limit.get("lower", "0")), float(limit.get("upper", "0"))
        joints.append(UrdfJoint(
            name=j.get("name"),
            type=jtype,
            parent=j.find("parent").get("link"),
            child=j.find("child").get("link"),
            origin=transform(_floats(origin.get("xyz") if origin is not None else None, "0 0 0"),
                             _floats(origin.get("rpy") if origin is not None else None, "0 0 0")),
            axis=a / np.linalg.norm(a),
            lower=lo,
            upper=hi,
            mimic=None if mimic is None else (mimic.get("joint"), float(mimic.get("multiplier", "1")),
                                              float(mimic.get("offset", "0"))),
        ))
    children = {j.child for j in joints}
    links = [l.get("name") for l in robot.findall("link")]
    roots = [l for l in links if l not in children] or [joints[0].parent]
    if len(roots) != 1:
        raise ValueError(f"{path}: expected one root link, found {roots}")
    # Topological order so that a parent's transform is ready before its children's.
    by_parent: dict[str, list[UrdfJoint]] = {}
    for j in joints:
        by_parent.setdefault(j.parent, []).append(j)
    ordered: list[UrdfJoint] = []
    stack = [roots[0]]
    while stack:
        link = stack.pop()
        for j in reversed(by_parent.get(link, [])):
            ordered.append(j)
            stack.append(j.child)
    if len(ordered) != len(joints):
        raise ValueError(f"{path}: joints not connected to the root {roots[0]}")
    return roots[0], ordered


def _rotations(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations about a fixed unit axis by angles (N,) (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


class HandModel:
    """A hand's kinematic tree with batched FK and position Jacobians for its tip and mid frames."""

    def __init__(self, root: str, joints: list[UrdfJoint], actuated: Sequence[str] | None = None,
                 frames: dict[str, str] | None = None, name: str = "", side: str = "right") -> None:
        self.name, self.side, self.root = name, side, root
        self.joints = joints
        self.movable = [j for j in joints if j.movable]
        self.full_names = tuple(j.name for j in self.movable)
        index = {n: i for i, n in enumerate(self.full_names)}
        if actuated is None:
            actuated = [j.name for j in self.movable if j.mimic is None]
        self.actuated = tuple(actuated)
        act = {n: i for i, n in enumerate(self.actuated)}
        # expand: u = q @ E.T + e0 (mimic chains resolved to their actuated driver).
        self._expand = np.zeros((len(self.movable), len(self.actuated)))
        self._offset = np.zeros(len(self.movable))
        by_name = {j.name: j for j in self.movable}
        for i, j in enumerate(self.movable):
            mult, off, cur = 1.0, 0.0, j
            while cur.name not in act:
                if cur.mimic is None:
                    raise ValueError(f"joint {cur.name} is neither actuated nor a mimic")
                d, m, o = cur.mimic
                # u_cur = m u_d + o  =>  u_j = (mult m) u_d + (off + mult o)
                mult, off, cur = mult * m, off + mult * o, by_name[d]
            self._expand[i, act[cur.name]] = mult
            self._offset[i] = off
        self.lower = np.array([by_name[n].lower for n in self.actuated])
        self.upper = np.array([by_name[n].upper for n in self.actuated])
        self._full_index = np.array([index[j.name] if j.movable else -1 for j in joints])
        # Tip / mid frames: by convention `<finger>_tip` / `<finger>_mid` links, unless given.
        links = {j.child for j in joints} | {root}
        if frames is None:
            frames = {f"{f}_{k}": f"{f}_{k}" for f in FINGER_ORDER for k in ("mid", "tip")
                      if f"{f}_{k}" in links}
        self.frames = dict(frames)
        self.fingers = tuple(f for f in FINGER_ORDER if f"{f}_tip" in self.frames)
        self._chain_masks()

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_urdf(cls, path: str | Path, actuated: Sequence[str] | None = None,
                  frames: dict[str, str] | None = None, name: str = "", side: str = "right") -> HandModel:
        root, joints = parse_urdf(path)
        return cls(root, joints, actuated, frames, name or Path(path).stem, side)

    @classmethod
    def load(cls, name: str, side: str) -> HandModel:
        """One of our hand descriptions: name "leap_v1" | "leap_v2", side "left" | "right"."""
        from devices.hands import joint_names

        path = HANDS_DIR / f"{name}_{side}.urdf"
        if not path.exists():
            raise ValueError(f"no hand description {path.name}")
        return cls.from_urdf(path, actuated=joint_names(name), name=name, side=side)

    def _chain_masks(self) -> None:
        """Which movable joints each frame depends on (for sparse Jacobians)."""
        parent_joint = {j.child: j for j in self.joints}
        self._depends: dict[str, np.ndarray] = {}
        for frame, link in self.frames.items():
            mask = np.zeros(len(self.movable), dtype=bool)
            while link in parent_joint:
                j = parent_joint[link]
                if j.movable:
                    mask[self.full_names.index(j.name)] = True
                link = j.parent
            self._depends[frame] = mask

    # ----------------------------------------------------------------- joints
    @property
    def num_joints(self) -> int:
        return len(self.actuated)

    def expand(self, q: np.ndarray) -> np.ndarray:
        """Actuated (N, J) -> full (N, M) URDF joint values."""
        return np.asarray(q, dtype=float) @ self._expand.T + self._offset

    def clip(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.lower, self.upper)

    def random_q(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Uniform joint configurations within limits (infinite limits: +-pi)."""
        lo = np.where(np.isfinite(self.lower), self.lower, -np.pi)
        hi = np.where(np.isfinite(self.upper), self.upper, np.pi)
        return rng.uniform(lo, hi, size=(n, self.num_joints))

    # ----------------------------------------------------------------- kinematics
    def link_transforms(self, u: np.ndarray, links: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Full joint values (N, M) -> link poses (N, 4, 4) in the root frame."""
        u = np.atleast_2d(np.asarray(u, dtype=float))
        n = u.shape[0]
        poses = {self.root: np.broadcast_to(np.eye(4), (n, 4, 4))}
        for j, k in zip(self.joints, self._full_index):
            t = poses[j.parent] @ j.origin
            if j.type in ("revolute", "continuous"):
                motion = np.zeros((n, 4, 4))
                motion[:, :3, :3] = _rotations(j.axis, u[:, k])
                motion[:, 3, 3] = 1.0
                t = t @ motion
            elif j.type == "prismatic":
                t = t.copy()
                t[:, :3, 3] += (t[:, :3, :3] @ j.axis) * u[:, k, None]
            poses[j.child] = t
        return poses if links is None else {l: poses[l] for l in links}

    def fk_full(self, u: np.ndarray) -> dict[str, np.ndarray]:
        """Full joint values (N, M) -> tip/mid frame positions (N, 3)."""
        poses = self.link_transforms(u)
        return {f: poses[link][:, :3, 3] for f, link in self.frames.items()}

    def fk(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """Actuated joints (N, J) -> tip/mid frame positions (N, 3) in the root frame."""
        return self.fk_full(self.expand(q))

    def points(self, frames: Sequence[str], q: np.ndarray) -> np.ndarray:
        """(N, P, 3) positions of the named frames."""
        pos = self.fk(q)
        return np.stack([pos[f] for f in frames], axis=1)

    def points_and_jacobian(self, frames: Sequence[str], q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, P, 3) and their Jacobian (N, P, 3, J) w.r.t. the actuated joints.

        Analytic: a revolute joint with world axis a at world point o moves a frame p at a x (p - o);
        mimic couplings enter through the chain rule (d u / d q = expand matrix)."""
        u = self.expand(np.atleast_2d(q))
        n = u.shape[0]
        poses = self.link_transforms(u)
        pts = np.stack([poses[self.frames[f]][:, :3, 3] for f in frames], axis=1)
        jac_full = np.zeros((n, len(frames), 3, len(self.movable)))
        for j, k in zip(self.joints, self._full_index):
            if k < 0:
                continue
            rows = [i for i, f in enumerate(frames) if self._depends[f][k]]
            if not rows:
                continue
            frame = poses[j.parent] @ j.origin  # joint frame (the axis is fixed in it)
            a = frame[:, :3, :3] @ j.axis  # (N, 3)
            if j.type == "prismatic":
                jac_full[:, rows, :, k] = a[:, None, :]
            else:
                jac_full[:, rows, :, k] = np.cross(a[:, None, :], pts[:, rows] - frame[:, None, :3, 3])
        return pts, jac_full @ self._expand
