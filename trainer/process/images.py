"""Palm frames for the policy: upright, square, 224 x 224, JPEG."""
from __future__ import annotations

import cv2
import numpy as np

from contract.frames import upright


def square(img: np.ndarray, size: int) -> np.ndarray:
    """The centre square of `img`, resized to size x size."""
    h, w = img.shape[:2]
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    crop = img[y0 : y0 + s, x0 : x0 + s]
    if s == size:
        return np.ascontiguousarray(crop)
    # Area averaging only pays for strong reductions; 240 -> 224 is near 1:1, where bilinear looks the
    # same and costs a quarter (0.09 vs 0.42 ms a frame).
    interpolation = cv2.INTER_AREA if s > 2 * size else cv2.INTER_LINEAR
    return cv2.resize(crop, (size, size), interpolation=interpolation)


def policy_image(jpeg: bytes, rotation: int, size: int, quality: int) -> bytes:
    """Undo the mounting rotation, centre-crop to a square, resize, re-encode."""
    # libjpeg only warns on stderr about most damage; a frame cut short or not a JPEG is refused here.
    if jpeg[:2] != b"\xff\xd8" or b"\xff\xd9" not in jpeg[-16:]:
        raise ValueError("not a complete JPEG (no start or end marker)")
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not a decodable JPEG")
    img = square(upright(img, rotation), size)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return buf.tobytes()


def pack(blobs: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """Byte strings -> (concatenated uint8 data, offsets (n + 1,)): blob i is data[off[i]:off[i+1]]."""
    offsets = np.zeros(len(blobs) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(b) for b in blobs])
    data = np.frombuffer(b"".join(blobs), dtype=np.uint8) if blobs else np.zeros(0, np.uint8)
    return data, offsets


def unpack(data: np.ndarray, offsets: np.ndarray, i: int) -> bytes:
    return bytes(data[offsets[i] : offsets[i + 1]])
