"""Palm image decoding and augmentation, per sample and reproducible.

JPEG decode with OpenCV (libjpeg-turbo) in the loader's workers. Training: a crop of `crop_ratio`
of each side at a random place, resized back to `image_size`, then colour jitter (brightness,
contrast, saturation, hue in a random order, each as torchvision's ColorJitter defines it, computed
with OpenCV on uint8, which is faster), each camera of a sample with its own draws. Every random
number comes from the sample's own seed (drawn by the sampler with the sample), so a batch is the
same with 0 or 8 workers. Evaluation and inference (`eval_image`): the centre crop of the same
ratio, resized, no jitter, so that a policy sees the scale it was trained at. The default values
are UMI's (Chi et al. 2024, its timm diffusion-policy workspace config: RandomCrop ratio 0.95,
ColorJitter 0.3 / 0.4 / 0.5 / 0.08).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from trainer.data.replay import DataError
from yamlconfig import ConfigValueError


@dataclass
class AugmentConfig:
    enabled: bool = True
    crop_ratio: float = 0.95  # side of the random crop / side of the image (1: no crop)
    brightness: float = 0.3  # factor uniform in [1 - b, 1 + b]
    contrast: float = 0.4
    saturation: float = 0.5
    hue: float = 0.08  # shift uniform in [-h, h] of a full turn

    def __post_init__(self) -> None:
        if not 0.1 <= self.crop_ratio <= 1.0:
            raise ConfigValueError("crop_ratio", f"must be between 0.1 and 1, got {self.crop_ratio!r}")
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigValueError(name, f"must be between 0 and 1, got {getattr(self, name)!r}")
        if not 0.0 <= self.hue <= 0.5:
            raise ConfigValueError("hue", f"must be between 0 and 0.5, got {self.hue!r}")


def decode_jpeg(jpeg: np.ndarray, what: str = "image") -> np.ndarray:
    """JPEG bytes -> (H, W, 3) uint8 RGB; DataError for an empty or undecodable frame."""
    if not len(jpeg):
        raise DataError(f"{what}: no JPEG at this step (an invalid step used as a sample?)")
    bgr = cv2.imdecode(np.asarray(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{what}: JPEG does not decode (a damaged dataset; rebuild it with `dexwild process`)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _crop_resize(rgb: np.ndarray, y: int, x: int, side_h: int, side_w: int, size: int) -> np.ndarray:
    crop = rgb[y : y + side_h, x : x + side_w]
    if crop.shape[0] == size and crop.shape[1] == size:
        return np.ascontiguousarray(crop)
    # INTER_AREA when shrinking (no aliasing), linear when enlarging a crop back to size.
    interp = cv2.INTER_AREA if crop.shape[0] > size else cv2.INTER_LINEAR
    return cv2.resize(crop, (size, size), interpolation=interp)


def _chw(rgb: np.ndarray) -> np.ndarray:
    # numpy, not torch: a torch copy of a small image may wake its thread pool (ms under load).
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))  # (3, H, W) uint8


def eval_image(rgb: np.ndarray, image_size: int, crop_ratio: float = 1.0) -> np.ndarray:
    """The evaluation/inference view: centre crop of `crop_ratio`, resized; (3, S, S) uint8."""
    h, w = rgb.shape[:2]
    sh, sw = max(1, round(h * crop_ratio)), max(1, round(w * crop_ratio))
    return _chw(_crop_resize(rgb, (h - sh) // 2, (w - sw) // 2, sh, sw, image_size))


def adjust(img: np.ndarray, op: str, factor: float) -> np.ndarray:
    """One jitter op on a uint8 RGB image, as torchvision's adjust_<op> defines it (a blend with black,
    with the mean grey, with the grey image; hue: a shift of H), saturating at 0 and 255 as its uint8
    path does. OpenCV on uint8 rather than torchvision's tensor ops: ~5x faster (about 1 ms for all
    four on a 224 px image); hue is shifted in 8-bit HSV, in steps of 360/256 degrees."""
    if op == "brightness":
        return cv2.addWeighted(img, factor, img, 0.0, 0.0)
    if op == "contrast":
        mean = float(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).mean())  # ITU-R 601 luma, as torchvision
        return cv2.addWeighted(img, factor, img, 0.0, mean * (1 - factor))
    if op == "saturation":
        grey = cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
        return cv2.addWeighted(img, factor, grey, 1 - factor, 0.0)
    if op == "hue":
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV_FULL)  # H in 0..255 for the full turn
        h = hsv[..., 0]
        h += np.uint8(round(factor * 256) % 256)  # uint8 arithmetic wraps around the circle
        return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB_FULL)
    raise ValueError(f"unknown jitter {op!r}")


def jitter_draws(cfg: AugmentConfig, rng: np.random.Generator) -> list[tuple[str, float]]:
    """The jitter ops and factors of one image, in the random order they apply."""
    draws = []
    for op in ("brightness", "contrast", "saturation"):
        amount = getattr(cfg, op)
        if amount:
            draws.append((op, float(rng.uniform(1 - amount, 1 + amount))))
    if cfg.hue:
        draws.append(("hue", float(rng.uniform(-cfg.hue, cfg.hue))))
    return [draws[i] for i in rng.permutation(len(draws))]


def train_image(rgb: np.ndarray, image_size: int, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Random crop (resized back) and colour jitter, all drawn from `rng`; (3, S, S) uint8."""
    h, w = rgb.shape[:2]
    sh, sw = max(1, round(h * cfg.crop_ratio)), max(1, round(w * cfg.crop_ratio))
    y, x = int(rng.integers(0, h - sh + 1)), int(rng.integers(0, w - sw + 1))
    img = _crop_resize(rgb, y, x, sh, sw, image_size)
    for op, factor in jitter_draws(cfg, rng):
        img = adjust(img, op, factor)
    return _chw(img)


def sample_images(jpegs: list[np.ndarray], labels: list[str], image_size: int, cfg: AugmentConfig,
                  seed: int | None) -> torch.Tensor:
    """(C, 3, S, S) uint8 from one JPEG per camera (`labels` name them in errors): augmented from
    `seed`, or the eval view if None."""
    rng = np.random.default_rng(seed) if seed is not None and cfg.enabled else None
    out = []
    for label, jpeg in zip(labels, jpegs):
        rgb = decode_jpeg(jpeg, label)
        if rng is None:
            out.append(eval_image(rgb, image_size, cfg.crop_ratio if cfg.enabled else 1.0))
        else:
            out.append(train_image(rgb, image_size, cfg, rng))
    return torch.from_numpy(np.stack(out))
