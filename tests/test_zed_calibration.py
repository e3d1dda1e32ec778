"""The stereo tracking camera's calibration on the device side: the ZED factory file (SN<serial>.conf)
and both eyes' calibrations from the rig YAML (devices/stereo_calibration.py)."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from contract import topics as T
from contract.stereo import baseline_m, extrinsics
from devices.config import IntrinsicsConfig, StereoConfig, TrackingCameraConfig
from devices.stereo_calibration import StereoCalibrationError, read_zed_conf, stereo_pair
from tests.helpers import ZED_CONF, rodrigues, write


def _camera(resolution=(2560, 720), **stereo) -> TrackingCameraConfig:
    return TrackingCameraConfig(name="tracking", resolution=resolution, stereo=StereoConfig(**stereo))


@pytest.fixture
def zed(tmp_path) -> Path:
    path = tmp_path / "SN12345678.conf"
    path.write_text(ZED_CONF)
    return path


# -- the ZED calibration file ---------------------------------------------------------------------


def test_a_zed_file_gives_both_eyes_and_the_extrinsics_in_our_convention(zed):
    left, right = stereo_pair(_camera(calibration_file=str(zed)))
    assert (left.width, left.height, left.frame_id) == (1280, 720, T.TRACKING_FRAME)
    assert (right.width, right.height, right.frame_id) == (1280, 720, T.TRACKING_RIGHT_FRAME)
    np.testing.assert_allclose(left.K, [[700.18, 0, 639.535], [0, 700.06, 361.7065], [0, 0, 1]])
    np.testing.assert_allclose(right.K, [[699.52, 0, 644.31], [0, 699.43, 357.6], [0, 0, 1]])
    assert left.D == (-0.171204, 0.0254871, 0.000121315, -0.000326187, -0.000923122)  # k1 k2 p1 p2 k3
    assert right.D[0] == -0.169981
    R, t = extrinsics(left, right)
    # The right eye 62.97 mm to the right: x_right = R x_left + t with t_x = -baseline; TY, TZ as
    # written (millimetres); R from the Rodrigues vector (RX, CV, RZ), mapping left to right.
    np.testing.assert_allclose(t, [-0.0629713, 0.0000412, -0.0002172], atol=1e-9)
    np.testing.assert_allclose(R, rodrigues([-0.00118, 0.00312, 0.00071]), atol=1e-9)
    assert baseline_m(left, right) == pytest.approx(0.0629717, abs=1e-6)


@pytest.mark.parametrize("resolution, mode_fx", [((1344, 376), 350.09), ((4416, 1242), 1400.36), ((3840, 1080), 1400.36)])
def test_the_section_is_picked_by_the_per_eye_size(zed, resolution, mode_fx):
    left, _ = stereo_pair(_camera(resolution, calibration_file=str(zed)))
    assert (left.width, left.height) == (resolution[0] // 2, resolution[1])
    assert left.K[0, 0] == mode_fx


def test_keys_are_case_insensitive_and_one_ty_tz_may_serve_every_mode(tmp_path):
    text = ZED_CONF.replace("TY_HD=0.0412\n", "").replace("TZ_HD=-0.2172\n", "").replace("fx=700.18", "FX=700.18")
    text = text.replace("[STEREO]\n", "[STEREO]\nTY=0.5\nTZ=-0.25\n")
    path = write(tmp_path, text, "SN1.conf")
    zed = read_zed_conf(path, (1280, 720))
    assert zed.mode == "HD" and zed.K_left[0, 0] == 700.18
    np.testing.assert_allclose(zed.t, [-0.0629713, 0.0005, -0.00025])


def test_p1_p2_k3_may_be_left_out(tmp_path):
    text = ZED_CONF.replace("p1=0.000121315\np2=-0.000326187\nk3=-0.000923122\n\n[RIGHT_CAM_HD]", "\n[RIGHT_CAM_HD]")
    zed = read_zed_conf(write(tmp_path, text, "SN1.conf"), (1280, 720))
    assert zed.D_left == (-0.171204, 0.0254871, 0.0, 0.0, 0.0)


BAD_FILES = [
    # (change to the file, per-eye size, what the one line must say)
    (lambda s: s.replace("fy=700.06\n", ""), (1280, 720), r"\[LEFT_CAM_HD\] has no fy$"),
    (lambda s: s.replace("fx=699.52", "fx=abc"), (1280, 720), r":{line}: \[RIGHT_CAM_HD\] fx: not a number: 'abc'"),
    (lambda s: s.replace("fx=699.52", "fx=699,52"), (1280, 720), r":{line}: \[RIGHT_CAM_HD\] fx: '699,52' has a decimal comma: write 699.52"),
    (lambda s: s.replace("fx=699.52", "fx=nan"), (1280, 720), r":{line}: \[RIGHT_CAM_HD\] fx: not a number: 'nan'"),
    (lambda s: s.replace("fx=699.52", "fx=1e999"), (1280, 720), r":{line}: \[RIGHT_CAM_HD\] fx: '1e999' is out of range"),
    (lambda s: s.replace("cx=644.31", "cx=2644.31"), (1280, 720), r":{line}: \[RIGHT_CAM_HD\] cx: 2644.31 is outside 0..1280 for a 1280x720 eye"),
    (lambda s: s.replace("Baseline=62.9713", "Baseline=0.0629713"), (1280, 720), r":{line}: \[STEREO\] Baseline: 0.0629713 mm is outside 10..1000 mm"),
    (lambda s: s.replace("Baseline=62.9713", "Baseline=6297.13"), (1280, 720), r":{line}: \[STEREO\] Baseline: 6297.13 mm is outside"),
    (lambda s: s.replace("Baseline=62.9713\n", ""), (1280, 720), r"\[STEREO\] has no Baseline$"),
    (lambda s: s.replace("TY_HD=0.0412\n", ""), (1280, 720), r"\[STEREO\] has no TY_HD \(or TY\)$"),
    (lambda s: s.replace("RX_HD=-0.00118", "RX_HD=1.2"), (1280, 720), r":{line}: \[STEREO\] RX_HD: 1.2 rad is not a small rotation"),
    (lambda s: s.replace("TZ_HD=-0.2172", "TZ_HD=-217.2"), (1280, 720), r":{line}: \[STEREO\] TZ_HD: -217.2 mm is more than 100 mm off"),
    (lambda s: s, (2208, 720), r"a 2208x720 eye is none of the ZED modes \(2K 2208x1242, FHD 1920x1080, HD 1280x720, VGA 672x376"),
    (lambda s: s.replace("[LEFT_CAM_HD]", "[LEFT_CAM_HD1]"), (1280, 720), r"no \[LEFT_CAM_HD\] section for the 1280x720 eye \(the file has: LEFT_CAM_2K, "),
    (lambda s: s.split("[STEREO]")[0], (1280, 720), r"no \[STEREO\] section"),
    (lambda s: s.replace("cy=357.6", "cy 357.6"), (1280, 720), r":{line}: not an INI line \(expected key=value or \[SECTION\]\): 'cy 357.6'"),
    (lambda s: s.replace("cy=357.6", "cy=357.6\nCY=357.7"), (1280, 720), r":{line}: cy given twice in its section"),
    (lambda s: "fx=1\n" + s, (1280, 720), r":1: fx before any \[SECTION\]"),
    (lambda s: s.replace("[LEFT_CAM_VGA]", "[LEFT_CAM_HD]"), (1280, 720), r":{line}: section \[LEFT_CAM_HD\] appears twice"),
    (lambda s: "", (1280, 720), r"empty, or not an INI file"),
]


@pytest.mark.parametrize("change, size, message", BAD_FILES)
def test_a_bad_zed_file_is_one_line_naming_the_file_and_key(tmp_path, change, size, message):
    text = change(ZED_CONF)
    # The line the message points at: the first line that differs from the good file.
    good, bad = ZED_CONF.splitlines(), text.splitlines()
    line = next((i + 1 for i, (a, b) in enumerate(zip(good, bad)) if a != b), len(bad))
    path = write(tmp_path, text, "SN1.conf")
    with pytest.raises(StereoCalibrationError) as info:
        read_zed_conf(path, size)
    got = str(info.value)
    assert "\n" not in got and got.startswith(str(path)), got
    assert re.search(message.format(line=line), got), got


def test_a_missing_or_binary_zed_file_is_one_line(tmp_path):
    with pytest.raises(StereoCalibrationError, match=r"SN0\.conf: no such file"):
        read_zed_conf(tmp_path / "SN0.conf", (1280, 720))
    (tmp_path / "SN1.conf").write_bytes(b"\xff\xfe\x00garbage\x80")
    with pytest.raises(StereoCalibrationError, match=r"SN1\.conf: not a text file"):
        read_zed_conf(tmp_path / "SN1.conf", (1280, 720))


# -- the calibration from the rig YAML ------------------------------------------------------------


def test_the_rig_yaml_calibration_gives_the_configured_extrinsics():
    cfg = TrackingCameraConfig(
        name="tracking", resolution=(2560, 720),
        intrinsics=IntrinsicsConfig(fx=701.0, fy=700.5, cx=640.5, cy=359.5, distortion=[-0.1, 0.02, 0, 0, 0]),
        stereo=StereoConfig(right_intrinsics=IntrinsicsConfig(fx=699.0, fy=698.5, cx=643.0, cy=361.0),
                            rotation=[0.002, -0.004, 0.001], translation=[-0.0631, 0.0004, -0.0002]))
    left, right = stereo_pair(cfg)
    np.testing.assert_allclose(left.K, [[701.0, 0, 640.5], [0, 700.5, 359.5], [0, 0, 1]])
    np.testing.assert_allclose(right.K, [[699.0, 0, 643.0], [0, 698.5, 361.0], [0, 0, 1]])
    assert left.D == (-0.1, 0.02, 0.0, 0.0, 0.0) and right.D == (0.0,) * 5
    R, t = extrinsics(left, right)
    np.testing.assert_allclose(R, rodrigues([0.002, -0.004, 0.001]), atol=1e-12)
    np.testing.assert_allclose(t, [-0.0631, 0.0004, -0.0002], atol=1e-12)
    # The simulated twin's view: no distortion, a default for an eye left out.
    default = np.array([[896.0, 0, 639.5], [0, 896.0, 359.5], [0, 0, 1]])
    left, right = stereo_pair(_camera(), default_K=default, undistorted=True)
    np.testing.assert_allclose(right.K, default)
    assert left.D == right.D == (0.0,) * 5


def test_an_eye_without_intrinsics_is_an_error_unless_a_default_is_given():
    with pytest.raises(StereoCalibrationError, match=r"tracking: a stereo camera needs intrinsics \(`dexwild calibrate`"):
        stereo_pair(_camera())
    cfg = _camera()
    cfg.intrinsics = IntrinsicsConfig(fx=700.0, fy=700.0, cx=640.0, cy=360.0)
    with pytest.raises(StereoCalibrationError, match=r"needs stereo\.right_intrinsics"):
        stereo_pair(cfg)
    with pytest.raises(StereoCalibrationError, match=r"2561 pixels wide does not split into two eyes"):
        stereo_pair(_camera((2561, 720)), default_K=np.eye(3))
    with pytest.raises(StereoCalibrationError, match=r"translation gives a 1 mm baseline"):
        stereo_pair(_camera(translation=[-0.001, 0.0, 0.0]), default_K=np.eye(3))
