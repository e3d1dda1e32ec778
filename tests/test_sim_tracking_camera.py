"""The simulated tracking camera: rendered marker corners against the cube's geometry, occlusion,
its readings, its camera effects (noise, blur, motion blur, JPEG quality) and their config. The other
simulated devices are tests/test_sim_devices.py."""
from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.config import load_rig_config
from contract import topics
from contract.samples import CameraIntrinsics, JsonRecord, Pose
from contract.wrist_cube import wrist_cube
from devices.config import (
    IntrinsicsConfig,
    SimulationConfig,
    TrackingCameraConfig,
)
from devices.sim import (
    CubeView,
    SimTrackingCamera,
    SimWorld,
    TrackingRenderer,
    default_camera_matrix,
)
from tests.conftest import CONFIGS
from tests.sim_helpers import decode, make_sim_device, two_hand_world
from yamlconfig import ConfigError


def _detector() -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_1000), params)


def _detect(image: np.ndarray) -> dict[int, np.ndarray]:
    corners, ids, _ = _detector().detectMarkers(image)
    return {} if ids is None else {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel())}


@pytest.fixture(scope="module")
def world_lr() -> SimWorld:
    return two_hand_world()


@pytest.mark.parametrize("depth", [0.5, 1.0])
def test_rendered_marker_corners_are_subpixel_accurate(depth):
    width, height = 1280, 720
    # Sharp: this checks where the render puts the corners; optical blur rounds them, which OpenCV's
    # corner (not edge) sub-pixel model reads a few hundredths of a pixel inward.
    renderer = TrackingRenderer(width, height, default_camera_matrix(width, height), seed=0, blur_px=0.0)
    assert _detect(renderer.background) == {}  # the background never yields a marker
    world = SimWorld(SimulationConfig(seed=0, occlusion_share=0.0, out_of_view_share=0.0), ["right"])
    cube = wrist_cube("right")
    errors = []
    for t in np.linspace(0.0, 200.0, 24):
        R, p = world.cube_in_camera("right", t)
        p = p / p[2] * depth  # same line of sight and orientation, at the test depth
        frame, (seen,) = renderer.render([CubeView(cube, R, p)])
        found = _detect(frame)
        assert set(found) <= set(seen.faces)
        for marker_id, corners in found.items():
            truth = renderer.project(cube.markers[marker_id].corners @ R.T + p)
            errors.extend(np.linalg.norm(corners - truth, axis=1))
    assert len(errors) >= 24 * 4 * 2  # at least two faces per frame on average
    assert np.median(errors) < 0.3, f"median corner error {np.median(errors):.3f} px at {depth} m"


def test_occluded_cubes_show_no_markers_and_visible_ones_do():
    world = SimWorld(SimulationConfig(seed=1, occlusion_share=0.3, out_of_view_share=0.0), ["left", "right"])
    cam = SimTrackingCamera(TrackingCameraConfig(name="tracking"), world, 0, ["left", "right"])
    ids = {s: set(wrist_cube(s).markers) for s in ("left", "right")}
    ts = np.arange(0.0, 60.0, 0.05)
    occluded = [t for t in ts if world.occluded("right", t) and world.in_view("right", t)][::7][:6]
    visible = [t for t in ts if not world.occluded("right", t) and not world.occluded("left", t)][::97][:6]
    assert len(occluded) >= 3 and len(visible) >= 3
    for t in occluded + visible:
        readings = {r.topic: r.payload for r in cam.sample(t)}
        found = set(_detect(decode(readings[topics.TRACKING_IMAGE])))
        for side in ("left", "right"):
            rec = readings[topics.sim_cube_visibility(side)].data
            assert rec["occluded"] == world.occluded(side, t)
            assert found & ids[side] <= set(rec["faces"])  # nothing shows that the record calls hidden
            if rec["occluded"]:
                assert rec["faces"] == [] and not rec["visible"] and not (found & ids[side])
            elif rec["visible"]:
                assert found & ids[side], (t, side, rec)


def test_tracking_camera_readings(world_lr):
    intr = IntrinsicsConfig(fx=800.0, fy=810.0, cx=320.0, cy=240.0)
    cfg = TrackingCameraConfig(name="tracking", resolution=(640, 480), rotation=90, intrinsics=intr)
    cam = make_sim_device(cfg, world_lr, 1_000_000, ["left", "right"])
    assert isinstance(cam, SimTrackingCamera)
    (calib,) = cam.latched()
    assert calib.latched and calib.topic == topics.TRACKING_CALIBRATION
    assert isinstance(calib.payload, CameraIntrinsics) and calib.payload.K[0, 0] == 800.0
    readings = {r.topic: r for r in cam.sample(2.5)}
    image = decode(readings[topics.TRACKING_IMAGE].payload)
    assert image.shape == (640, 480, 3)  # delivered turned 90 degrees; intrinsics are the sensor's
    unrotated, _ = cam.render(2.5)
    back = cv2.rotate(image, cv2.ROTATE_90_COUNTERCLOCKWISE)
    assert np.mean(np.abs(back.astype(float) - unrotated)) < 4.0
    assert readings[topics.TRACKING_IMAGE].capture_mono_ns is None
    pose = readings[topics.sim_wrist_pose("left")]
    assert pose.capture_mono_ns == 1_000_000 + 2_500_000_000
    assert isinstance(pose.payload, Pose) and pose.payload.frame_id == topics.TRACKING_FRAME
    R, p = world_lr.wrist_in_camera("left", 2.5)
    np.testing.assert_allclose(pose.payload.position, p)
    assert isinstance(readings[topics.sim_cube_visibility("right")].payload, JsonRecord)
    assert {t.topic for t in cam.topics()} == set(readings) | {topics.TRACKING_CALIBRATION}


def _camera(world: SimWorld, **fields) -> SimTrackingCamera:
    return SimTrackingCamera(TrackingCameraConfig(name="tracking", **fields), world, 0, list(world.sides))


def _gray(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(np.float64)


def _fastest(world: SimWorld, side: str) -> float:
    """A scene time at which the cube moves fastest (in view, not occluded)."""
    ts = np.arange(0.0, 120.0, 1 / 60)
    p = np.array([world.cube_in_camera(side, t)[1] for t in ts])
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1)
    speed[[not world.in_view(side, t) or world.occluded(side, t) for t in ts[:-1]]] = 0.0
    return float(ts[int(np.argmax(speed))])


def test_tracking_camera_defaults_are_a_webcams():
    cfg = TrackingCameraConfig(name="tracking")
    assert (cfg.optical_blur_px, cfg.noise_sigma, cfg.exposure_ms, cfg.jpeg_quality) == (0.7, 2.0, 4.0, 90)
    r = TrackingRenderer(64, 48, default_camera_matrix(64, 48))  # the renderer's own defaults are the same
    assert (r.blur_px, r.noise_sigma) == (cfg.optical_blur_px, cfg.noise_sigma)


@pytest.mark.parametrize("sigma", [2.0, 5.0])
def test_tracking_camera_noise_has_the_configured_sigma(sigma):
    world = SimWorld(SimulationConfig(seed=1, occlusion_share=0.0), ["right"])
    clean, _ = _camera(world, optical_blur_px=0.0, noise_sigma=0.0, exposure_ms=0.0).render(3.0)
    noisy, _ = _camera(world, optical_blur_px=0.0, noise_sigma=sigma, exposure_ms=0.0).render(3.0)
    diff = _gray(noisy) - _gray(clean)  # what the tracker sees: the grey image
    assert abs(diff.mean()) < 0.05 and diff.std() == pytest.approx(sigma, rel=0.08), diff.std()
    other, _ = _camera(world, optical_blur_px=0.0, noise_sigma=sigma, exposure_ms=0.0).render(3.0 + 1 / 60)
    other_clean, _ = _camera(world, optical_blur_px=0.0, noise_sigma=0.0, exposure_ms=0.0).render(3.0 + 1 / 60)
    corr = np.corrcoef(diff.ravel(), (_gray(other) - _gray(other_clean)).ravel())[0, 1]
    assert abs(corr) < 0.05  # fresh noise in the next frame


def test_tracking_camera_blur_and_motion_blur():
    world = SimWorld(SimulationConfig(seed=1, occlusion_share=0.0, out_of_view_share=0.0), ["right"])
    t = _fastest(world, "right")
    cube = wrist_cube("right")
    R, p = world.cube_in_camera("right", t)
    sharp = _camera(world, optical_blur_px=0.0, noise_sigma=0.0, exposure_ms=0.0)
    moved_px = np.abs(sharp.renderer.project(cube.vertices() @ R.T + p)
                      - sharp.renderer.project(cube.vertices() @ world.cube_in_camera("right", t + 0.008)[0].T
                                               + world.cube_in_camera("right", t + 0.008)[1])).max()
    assert moved_px > 2.0  # the cube moves a few pixels during an 8 ms exposure here
    uv = sharp.renderer.project(cube.vertices() @ R.T + p)
    (x0, y0), (x1, y1) = (uv.min(axis=0) - 12).astype(int), (uv.max(axis=0) + 12).astype(int)
    box = np.s_[y0:y1, x0:x1]  # the whole cube, smear included

    def sharpness(cam: SimTrackingCamera) -> float:
        frame, _ = cam.render(t)
        g = _gray(frame)[box]
        return float(np.abs(np.diff(g, axis=1)).max())

    s0 = sharpness(sharp)
    assert sharpness(_camera(world, optical_blur_px=1.0, noise_sigma=0.0, exposure_ms=0.0)) < 0.8 * s0
    assert sharpness(_camera(world, optical_blur_px=0.0, noise_sigma=0.0, exposure_ms=8.0)) < 0.8 * s0
    # The smear is centred on the mid-exposure pose (the frame's ground truth): the frame is nearer
    # an instant's frame at that pose than to those at the opening and the closing of the shutter.
    smeared = _gray(_camera(world, optical_blur_px=0.0, noise_sigma=0.0, exposure_ms=8.0).render(t)[0])[box]
    dist = [np.abs(smeared - _gray(sharp.render(t + dt)[0])[box]).mean() for dt in (-0.004, 0.0, 0.004)]
    assert dist[1] < 0.7 * min(dist[0], dist[2]), dist


def test_tracking_camera_effects_load_from_the_rig_and_are_bounded(tmp_path):
    shipped = (CONFIGS / "sim-single.yaml").read_text()

    def rig_with(values: dict[str, str]) -> Path:
        text = shipped
        for name, value in values.items():  # the shipped rig spells every effect out
            text, n = re.subn(rf"(?m)^(    {name}:) [^ #\n]+", rf"\g<1> {value}", text)
            assert n == 1, name
        path = tmp_path / "rig.yaml"
        path.write_text(text)
        return path

    values = {"optical_blur_px": "1.2", "noise_sigma": "3.5", "exposure_ms": "8", "jpeg_quality": "75"}
    rig = load_rig_config(rig_with(values), tmp_path / "data")
    (cam,) = [d for d in rig.devices if isinstance(d, TrackingCameraConfig)]
    assert (cam.optical_blur_px, cam.noise_sigma, cam.exposure_ms, cam.jpeg_quality) == (1.2, 3.5, 8.0, 75)
    device = make_sim_device(cam, SimWorld(rig.simulation, rig.sides), 0, rig.sides)
    assert (device.renderer.blur_px, device.renderer.noise_sigma) == (1.2, 3.5)
    index = next(i for i, d in enumerate(rig.devices) if isinstance(d, TrackingCameraConfig))
    for name, bad in (("noise_sigma", "-1"), ("exposure_ms", "500"), ("optical_blur_px", "11")):
        with pytest.raises(ConfigError) as info:
            load_rig_config(rig_with({name: bad}), tmp_path / "data")
        assert f"devices[{index}].{name}: must be between" in str(info.value), str(info.value)


def test_tracking_camera_jpeg_quality(world_lr):
    sizes = [len(_camera(world_lr, jpeg_quality=q).sample(4.0)[0].payload.data) for q in (60, 95)]
    assert sizes[0] < 0.7 * sizes[1]
