"""The robot's observation turned into the policy's inputs, as the training data pipeline makes them.

Images: `dexwild process` centre-crops each palm frame to a square and resizes it to the dataset's
224 px (trainer/process/images.py); the loader then takes the centre crop of `crop_ratio` and resizes
it to the policy's `image_size` (trainer/data/augment.py `eval_image`, the evaluation view). The same
two steps here, minus the JPEG round trip. State: `data/state` from the EE pose history by the
dataset's own formula (trainer/process/representation.py `build_state`), rows t-To+1 .. t.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trainer.data.augment import eval_image
from trainer.infer.chunk import Observation, ObservationError, split_poses
from trainer.process.config import ProcessConfig
from trainer.process.images import square
from trainer.process.representation import build_state

DATASET_IMAGE_SIZE = ProcessConfig.image_size  # the stored palm images' default (a checkpoint says its own)
MAX_SIDE = 4096  # pixels: a larger frame is a mistake (or an attack), not a palm camera
MAX_POSES = 1024  # rows of EE pose history accepted (only the last history + To are used)


@dataclass(frozen=True)
class Layout:
    """What a policy's inputs and outputs are made of, from its widths (docs/FORMAT.md)."""

    sides: int  # S: hands
    joints: int  # J per hand
    history: int  # H: EE positions of past steps in each state row
    state_steps: int  # To: state rows per observation
    cameras: tuple[str, ...]
    image_size: int  # the policy's input
    crop_ratio: float
    dataset_image_size: int  # the side of the square palm images it was trained on

    @property
    def poses_needed(self) -> int:
        return self.history + self.state_steps


def layouts(action_dim: int, state_dim: int) -> list[tuple[int, int, int]]:
    """(sides, joints, history) that fit the widths: action S*(9+J), state 3*S*H (+9 when S = 2)."""
    out = []
    for s, extra in ((1, 0), (2, 9)):
        per, rest = divmod(action_dim, s)
        hist, left = divmod(state_dim - extra, 3 * s)
        if not rest and per >= 9 and not left and hist >= 1:
            out.append((s, per - 9, hist))
    return out


def square_view(rgb: np.ndarray, size: int = DATASET_IMAGE_SIZE) -> np.ndarray:
    """As `dexwild process` stores a palm frame (without its JPEG)."""
    return square(rgb, size)


def check_image(name: str, img: object) -> np.ndarray:
    if not isinstance(img, np.ndarray):
        raise ObservationError(f"images[{name!r}]: expected a numpy array, got {type(img).__name__}")
    if img.dtype != np.uint8:
        raise ObservationError(f"images[{name!r}]: dtype {img.dtype}, expected uint8 (RGB 0..255)")
    if img.ndim != 3 or img.shape[2] != 3:
        raise ObservationError(f"images[{name!r}]: shape {tuple(img.shape)}, expected (H, W, 3) RGB")
    if not 16 <= min(img.shape[:2]) or max(img.shape[:2]) > MAX_SIDE:
        raise ObservationError(f"images[{name!r}]: {img.shape[1]}x{img.shape[0]} px, expected sides of 16 to "
                               f"{MAX_SIDE} px")
    return img


def images_input(obs: Observation, layout: Layout) -> np.ndarray:
    """(C, 3, S, S) uint8 in the policy's camera order; ObservationError names a missing or bad camera."""
    if not isinstance(obs.images, dict):
        raise ObservationError(f"images: expected a dict camera -> image, got {type(obs.images).__name__}")
    missing = [c for c in layout.cameras if c not in obs.images]
    unknown = [c for c in obs.images if c not in layout.cameras]
    if missing or unknown:
        problems = ([f"missing {', '.join(missing)}"] if missing else []) + \
                   ([f"unknown {', '.join(str(c)[:40] for c in unknown[:4])}"] if unknown else [])
        raise ObservationError(f"images: {'; '.join(problems)} (the policy takes cameras {', '.join(layout.cameras)})")
    out = []
    for c in layout.cameras:
        rgb = square_view(check_image(c, obs.images[c]), layout.dataset_image_size)
        out.append(eval_image(rgb, layout.image_size, layout.crop_ratio))
    return np.stack(out)


def check_poses(ee_pose: object, layout: Layout) -> np.ndarray:
    """(n, S*9) float64 EE poses, finite, with usable rotations; a (S*9,) pose is one row."""
    width = 9 * layout.sides
    try:
        poses = np.asarray(ee_pose, np.float64)
    except (TypeError, ValueError):
        raise ObservationError(f"ee_pose: not an array of numbers (expected (n, {width}))") from None
    if poses.ndim == 1:
        poses = poses[None]
    if poses.ndim != 2 or poses.shape[1] != width or not 1 <= len(poses) <= MAX_POSES:
        raise ObservationError(f"ee_pose: shape {tuple(np.shape(ee_pose))}, expected (n, {width}): the last n <= "
                               f"{MAX_POSES} poses of {layout.sides} hand(s), position + 6-D rotation, oldest first "
                               f"(the policy uses the last {layout.poses_needed})")
    if not np.all(np.isfinite(poses)):
        raise ObservationError("ee_pose: holds NaN or infinity")
    r6 = poses.reshape(len(poses), layout.sides, 9)[..., 3:]
    a, b = r6[..., :3], r6[..., 3:]
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    if np.any(np.linalg.norm(a, axis=-1) < 1e-6) or np.any(cross < 1e-6 * np.linalg.norm(b, axis=-1) + 1e-12):
        raise ObservationError("ee_pose: a 6-D rotation is degenerate (its two rows must be non-zero and not "
                               "parallel: the first two rows of the rotation matrix)")
    return poses


def state_input(poses: np.ndarray, layout: Layout) -> np.ndarray:
    """(To, state_dim) float32: `data/state` rows of the last To steps, from the last H + To poses; a
    shorter history (an episode's first steps) repeats its oldest pose, as the dataset does."""
    need = layout.poses_needed
    poses = poses[-need:]
    if len(poses) < need:
        poses = np.concatenate([np.repeat(poses[:1], need - len(poses), axis=0), poses])
    p, R = split_poses(poses, layout.sides)
    return build_state(p, R, layout.history)[-layout.state_steps:].astype(np.float32)


def check_timestamp(timestamp: object) -> float:
    try:
        t = float(timestamp)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ObservationError(f"timestamp: not a number ({timestamp!r})") from None
    if not np.isfinite(t):
        raise ObservationError(f"timestamp: {t} is not finite")
    return t
