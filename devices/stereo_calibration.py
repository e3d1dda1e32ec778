"""A stereo tracking camera's two calibrations: from the vendor's ZED file or from the rig YAML.

`stereo_pair(cfg)` is the one function that both the real camera (devices/real.py) and its
simulated twin call, so both publish identical /tracking/calibration and
/tracking/calibration_right messages for the same config.

The ZED factory calibration file (`SN<serial>.conf`, what https://calib.stereolabs.com/?SN=<serial>
serves and the ZED SDK keeps in ~/zed/settings/) is an INI file:

    [LEFT_CAM_HD]            one section per eye and per-eye mode: 2K 2208x1242, FHD 1920x1080,
    fx=... fy=... cx=... cy=...      HD 1280x720, VGA 672x376 (ZED X: FHD1200 1920x1200, SVGA 960x600)
    k1=... k2=... p1=... p2=... k3=...   (p1 p2 k3 may be absent: 0)
    [RIGHT_CAM_HD] ...
    [STEREO]
    Baseline=62.97           millimetres, positive
    TY_HD=... TZ_HD=...      millimetres (newer files write TY / TZ once for all modes)
    RX_HD=... CV_HD=... RZ_HD=...   radians, a Rodrigues vector (CV is its y component)

Conventions, from what we relied on (facts, no code copied):
- Section and key names, the per-eye size -> mode table, and R = Rodrigues([RX, CV, RZ]):
  `initCalibration` in Stereolabs' zed-opencv-native / zed-open-capture `calibration.hpp`; keys
  are case-insensitive there (their reader lower-cases them), so here too.
- The sign of the translation: Stereolabs' own zed-opencv-calibration (`StereoCalib::setFrom` in
  stereo_calibration/include/opencv_calibration.hpp) turns the SDK's stereo transform into OpenCV's
  (x_right = R @ x_left + T, what cv2.stereoCalibrate returns) as T = (-Tx, Ty, Tz) with R's
  Rodrigues vector unchanged, noting that "the zed configuration file store[s] the absolute value
  of the Tx part". So here t = (-Baseline, TY, TZ) / 1000 and R maps left -> right, our
  convention. (RTAB-Map's CameraStereoZedOC negates TY and TZ as well; they are sub-millimetre,
  and docs/devices/stereo.md lists checking them on the first day with the camera.)
Newer files also carry [LEFT_DISTO] / [RIGHT_DISTO] (a rational model for the SDK's own use);
they are not read: the per-mode plumb_bob coefficients are what OpenCV's stereoRectify takes.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from contract.samples import CameraIntrinsics
from contract.stereo import stereo_calibrations
from devices.config import IntrinsicsConfig, TrackingCameraConfig

# Per-eye size -> the mode name of the ZED file's sections (calibration.hpp's table; ZED X modes too).
ZED_MODES: dict[tuple[int, int], str] = {
    (2208, 1242): "2K",
    (1920, 1080): "FHD",
    (1280, 720): "HD",
    (672, 376): "VGA",
    (1920, 1200): "FHD1200",
    (960, 600): "SVGA",
}
BASELINE_MM = (10.0, 1000.0)  # 1 cm .. 1 m: a ZED Mini is 63 mm, a ZED 2 120 mm
MAX_ROTATION_RAD = 0.5  # each Rodrigues component; a factory pair is within a few milliradians
MAX_OFFSET_MM = 100.0  # |TY|, |TZ|: the eyes are side by side
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_EYE_KEYS = ("fx", "fy", "cx", "cy", "k1", "k2")
_OPTIONAL_EYE_KEYS = ("p1", "p2", "k3")


class StereoCalibrationError(ValueError):
    """A stereo calibration cannot be made; str() is one line naming the file (and line, key)."""


@dataclass(frozen=True)
class ZedCalibration:
    """One mode of a ZED calibration file, in our conventions (metres, x_right = R @ x_left + t)."""

    path: Path
    mode: str  # e.g. "HD"
    size: tuple[int, int]  # per eye (width, height)
    K_left: np.ndarray
    D_left: tuple[float, ...]  # k1 k2 p1 p2 k3
    K_right: np.ndarray
    D_right: tuple[float, ...]
    R: np.ndarray  # (3, 3) left -> right
    t: np.ndarray  # (3,) metres

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.t))


@dataclass(frozen=True)
class _Value:
    text: str
    line: int


def _parse_ini(path: Path) -> dict[str, dict[str, _Value]]:
    """Sections (upper-cased) -> keys (lower-cased) -> value with its line. Strict: a line that is
    neither a section, a key=value, a comment nor blank, or a key given twice, is an error."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise StereoCalibrationError(f"{path}: no such file (the ZED calibration file, SN<serial>.conf)") from None
    except UnicodeDecodeError:
        raise StereoCalibrationError(f"{path}: not a text file (expected a ZED SN<serial>.conf INI file)") from None
    except OSError as e:
        raise StereoCalibrationError(f"{path}: cannot read: {e.strerror or e}") from None
    sections: dict[str, dict[str, _Value]] = {}
    current: dict[str, _Value] | None = None
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            name = line[1:-1].strip().upper()
            if name in sections:
                raise StereoCalibrationError(f"{path}:{number}: section [{name}] appears twice")
            current = sections[name] = {}
            continue
        key, sep, value = line.partition("=")
        key = key.strip().lower()
        if not sep or not key:
            raise StereoCalibrationError(f"{path}:{number}: not an INI line (expected key=value or [SECTION]): {line[:40]!r}")
        if current is None:
            raise StereoCalibrationError(f"{path}:{number}: {key} before any [SECTION]")
        if key in current:
            raise StereoCalibrationError(f"{path}:{number}: {key} given twice in its section (first on line {current[key].line})")
        current[key] = _Value(value.strip(), number)
    if not sections:
        raise StereoCalibrationError(f"{path}: empty, or not an INI file (expected a ZED SN<serial>.conf)")
    return sections


def _number(path: Path, section: str, key: str, v: _Value) -> float:
    at = f"{path}:{v.line}: [{section}] {key}"
    if "," in v.text and _NUMBER.fullmatch(v.text.replace(",", ".")):
        raise StereoCalibrationError(f"{at}: {v.text!r} has a decimal comma: write {v.text.replace(',', '.')}")
    if not _NUMBER.fullmatch(v.text):  # also refuses nan and inf, which float() would take
        raise StereoCalibrationError(f"{at}: not a number: {v.text[:30]!r}")
    value = float(v.text)
    if not math.isfinite(value):
        raise StereoCalibrationError(f"{at}: {v.text[:30]!r} is out of range")
    return value


def _shown(section: str, key: str) -> str:
    """A key as the ZED files write it (Baseline, TY_HD; fx in the eye sections)."""
    if section != "STEREO":
        return key
    return "Baseline" if key == "baseline" else key.upper()


def _get(path: Path, sections: dict, section: str, *keys: str, default: float | None = None) -> float:
    """The first of `keys` (lower case; alternative spellings) present in `section`, as a number."""
    values = sections[section]
    for key in keys:
        if key in values:
            return _number(path, section, _shown(section, key), values[key])
    if default is not None:
        return default
    names = _shown(section, keys[0]) + "".join(f" (or {_shown(section, k)})" for k in keys[1:])
    raise StereoCalibrationError(f"{path}: [{section}] has no {names}")


def _eye(path: Path, sections: dict, section: str, size: tuple[int, int]) -> tuple[np.ndarray, tuple[float, ...]]:
    fx, fy, cx, cy, k1, k2 = (_get(path, sections, section, k) for k in _EYE_KEYS)
    p1, p2, k3 = (_get(path, sections, section, k, default=0.0) for k in _OPTIONAL_EYE_KEYS)
    w, h = size
    for key, value, lo, hi in (("fx", fx, 1.0, 1e5), ("fy", fy, 1.0, 1e5), ("cx", cx, 0.0, w), ("cy", cy, 0.0, h)):
        if not lo <= value <= hi:
            line = sections[section][key].line
            raise StereoCalibrationError(f"{path}:{line}: [{section}] {key}: {value:g} is outside {lo:g}..{hi:g} "
                                         f"for a {w}x{h} eye")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, (k1, k2, p1, p2, k3)


def read_zed_conf(path: str | os.PathLike[str], size: tuple[int, int]) -> ZedCalibration:
    """The mode of a ZED SN<serial>.conf for a per-eye `size` (width, height); StereoCalibrationError
    (one line naming the file, line and key) for anything missing, unreadable or absurd."""
    path = Path(path)
    size = (int(size[0]), int(size[1]))
    mode = ZED_MODES.get(size)
    if mode is None:
        known = ", ".join(f"{m} {w}x{h}" for (w, h), m in ZED_MODES.items())
        raise StereoCalibrationError(f"{path}: a {size[0]}x{size[1]} eye is none of the ZED modes ({known}); "
                                     f"the tracking camera's resolution is both eyes side by side")
    sections = _parse_ini(path)
    for section in (f"LEFT_CAM_{mode}", f"RIGHT_CAM_{mode}", "STEREO"):
        if section not in sections:
            have = ", ".join(sections) or "none"
            raise StereoCalibrationError(f"{path}: no [{section}] section for the {size[0]}x{size[1]} eye "
                                         f"(the file has: {have})")
    K1, D1 = _eye(path, sections, f"LEFT_CAM_{mode}", size)
    K2, D2 = _eye(path, sections, f"RIGHT_CAM_{mode}", size)
    baseline = _get(path, sections, "STEREO", "baseline")
    if not BASELINE_MM[0] <= baseline <= BASELINE_MM[1]:
        line = sections["STEREO"]["baseline"].line
        raise StereoCalibrationError(f"{path}:{line}: [STEREO] Baseline: {baseline:g} mm is outside "
                                     f"{BASELINE_MM[0]:g}..{BASELINE_MM[1]:g} mm (it is in millimetres)")
    offsets = []
    for axis in ("ty", "tz"):
        keys = (f"{axis}_{mode.lower()}", axis)  # newer files write one TY / TZ for all modes
        value = _get(path, sections, "STEREO", *keys)
        if abs(value) > MAX_OFFSET_MM:
            key = next(k for k in keys if k in sections["STEREO"])
            raise StereoCalibrationError(f"{path}:{sections['STEREO'][key].line}: [STEREO] {key.upper()}: {value:g} mm "
                                         f"is more than {MAX_OFFSET_MM:g} mm off the baseline (it is in millimetres)")
        offsets.append(value)
    ty, tz = offsets
    rvec = []
    for key in ("rx", "cv", "rz"):
        value = _get(path, sections, "STEREO", f"{key}_{mode.lower()}")
        if abs(value) >= MAX_ROTATION_RAD:
            line = sections["STEREO"][f"{key}_{mode.lower()}"].line
            raise StereoCalibrationError(f"{path}:{line}: [STEREO] {key.upper()}_{mode}: {value:g} rad is not a "
                                         f"small rotation between the eyes (|r| < {MAX_ROTATION_RAD:g})")
        rvec.append(value)
    R, _ = cv2.Rodrigues(np.array(rvec, np.float64))
    t = np.array([-baseline, ty, tz]) / 1000.0  # the right eye sits at +x: t_x = -baseline (see above)
    return ZedCalibration(path, mode, size, K1, D1, K2, D2, R, t)


def eye_size(cfg: TrackingCameraConfig) -> tuple[int, int]:
    """One eye's (width, height): a side-by-side frame is two eyes wide."""
    width, height = (int(v) for v in cfg.resolution)
    if width % 2:
        raise StereoCalibrationError(f"{cfg.name}: a side-by-side frame {width} pixels wide does not split into two eyes")
    return width // 2, height


def _matrix(i: IntrinsicsConfig) -> np.ndarray:
    return np.array([[i.fx, 0.0, i.cx], [0.0, i.fy, i.cy], [0.0, 0.0, 1.0]])


def calibration_path(cfg: TrackingCameraConfig, base_dir: str | os.PathLike[str] | None = None) -> Path | None:
    """The ZED file of a stereo config, `~` expanded and a relative path taken from `base_dir`."""
    if cfg.stereo is None or not cfg.stereo.calibration_file:
        return None
    path = Path(cfg.stereo.calibration_file).expanduser()
    return path if base_dir is None or path.is_absolute() else Path(base_dir) / path


def stereo_pair(cfg: TrackingCameraConfig, base_dir: str | os.PathLike[str] | None = None, *,
                default_K: np.ndarray | None = None,
                undistorted: bool = False) -> tuple[CameraIntrinsics, CameraIntrinsics]:
    """Both eyes' calibration messages (left on TRACKING_FRAME, right on TRACKING_RIGHT_FRAME) of a
    stereo tracking camera: from its ZED file (`stereo.calibration_file`, relative to `base_dir`),
    else from `intrinsics` (left), `stereo.right_intrinsics` and `stereo.rotation` / `translation`.

    default_K: the intrinsics of an eye the config leaves out (the simulated twin's default; None:
    such an eye is an error). undistorted: zero distortion (the simulated twin renders none).
    """
    stereo = cfg.stereo
    if stereo is None:
        raise StereoCalibrationError(f"{cfg.name}: not a stereo camera (no `stereo:` block)")
    size = eye_size(cfg)
    path = calibration_path(cfg, base_dir)
    if path is not None:
        zed = read_zed_conf(path, size)
        K1, D1, K2, D2, R, t = zed.K_left, zed.D_left, zed.K_right, zed.D_right, zed.R, zed.t
    else:
        eyes = []
        for what, intr in (("intrinsics", cfg.intrinsics), ("stereo.right_intrinsics", stereo.right_intrinsics)):
            if intr is not None:
                eyes.append((_matrix(intr), tuple(float(d) for d in intr.distortion)))
            elif default_K is not None:
                eyes.append((np.asarray(default_K, np.float64), (0.0,) * 5))
            else:
                raise StereoCalibrationError(f"{cfg.name}: a stereo camera needs {what} (`dexwild calibrate` "
                                             "writes them) or stereo.calibration_file (the ZED SN<serial>.conf)")
        (K1, D1), (K2, D2) = eyes
        R, _ = cv2.Rodrigues(np.asarray(stereo.rotation, np.float64).reshape(3))
        t = np.asarray(stereo.translation, np.float64).reshape(3)
        baseline_mm = 1000.0 * float(np.linalg.norm(t))
        if not BASELINE_MM[0] <= baseline_mm <= BASELINE_MM[1]:
            raise StereoCalibrationError(f"{cfg.name}: stereo.translation gives a {baseline_mm:g} mm baseline, "
                                         f"outside {BASELINE_MM[0]:g}..{BASELINE_MM[1]:g} mm (it is in metres)")
    if undistorted:
        D1 = D2 = (0.0,) * 5
    return stereo_calibrations(size, K1, D1, K2, D2, R, t)
