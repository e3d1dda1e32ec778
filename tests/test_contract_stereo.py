"""A stereo pair's calibrations in the episode file: R and P survive the codec, and the pair's
extrinsics come back exactly from them (contract.stereo)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from contract import codec, topics
from contract.samples import CameraIntrinsics
from contract.stereo import StereoError, baseline_m, extrinsics, stereo_calibrations

K1 = np.array([[700.0, 0, 641.5], [0, 701.0, 359.0], [0, 0, 1]])
K2 = np.array([[703.0, 0, 637.0], [0, 702.0, 362.5], [0, 0, 1]])


def _pair(rvec=(0.01, -0.02, 0.005), t=(-0.063, 0.0008, -0.0004)):
    R = cv2.Rodrigues(np.array(rvec, float))[0]
    return R, np.array(t), stereo_calibrations((1280, 720), K1, (0.02, -0.01, 0, 0, 0), K2, (0.0,) * 5, R, t)


def _through_codec(msg: CameraIntrinsics) -> CameraIntrinsics:
    schema = codec.schema_for(CameraIntrinsics)
    return codec.decode(schema.name, schema.encoding, codec.encode(msg, 123))


def test_extrinsics_come_back_exactly_through_the_episode_codec():
    R, t, (left, right) = _pair()
    assert (left.frame_id, right.frame_id) == (topics.TRACKING_FRAME, topics.TRACKING_RIGHT_FRAME)
    left2, right2 = _through_codec(left), _through_codec(right)
    np.testing.assert_allclose(left2.P, left.P)
    np.testing.assert_allclose(right2.R, right.R)
    R2, t2 = extrinsics(left2, right2)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    assert baseline_m(left2, right2) == pytest.approx(np.linalg.norm(t), abs=1e-12)
    np.testing.assert_allclose(right2.K, K2)  # the unrectified intrinsics stay as calibrated


def test_a_mono_calibration_reads_as_identity_rectification_and_is_no_stereo_pair():
    mono = CameraIntrinsics(1280, 720, K1, (0.0,) * 5, topics.TRACKING_FRAME)
    back = _through_codec(mono)
    np.testing.assert_allclose(back.R, np.eye(3))
    np.testing.assert_allclose(back.P, np.hstack([K1, np.zeros((3, 1))]))
    with pytest.raises(StereoError, match="zero baseline"):
        extrinsics(back, back)
    with pytest.raises(StereoError, match="R and P"):
        extrinsics(mono, mono)


def test_a_calibration_without_R_and_P_from_another_program_reads_as_mono():
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    data = CameraCalibration(frame_id="cam", width=640, height=480, K=K1.ravel().tolist()).SerializeToString()
    back = codec.decode(CameraCalibration.DESCRIPTOR.full_name, "protobuf", data)
    assert back.R is None and back.P is None


def test_a_hostile_right_calibration_is_a_stereo_error():
    _, _, (left, right) = _pair()
    bad_R = CameraIntrinsics(right.width, right.height, right.K, right.D, right.frame_id, R=2 * right.R, P=right.P)
    with pytest.raises(StereoError, match="not a rotation"):
        extrinsics(left, bad_R)
    nan_P = right.P.copy()
    nan_P[0, 3] = np.nan
    with pytest.raises(StereoError, match="non-finite"):
        extrinsics(left, CameraIntrinsics(right.width, right.height, right.K, right.D, right.frame_id, R=right.R, P=nan_P))
