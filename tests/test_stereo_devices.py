"""The stereo tracking camera on the device side (the ZED file itself: test_zed_calibration.py): the
simulated ZED Mini end to end (recorded, detected, replayed), the real adapter, the live check
and the rig config's checks. Real files, real OpenCV, the official episode reader."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from app.config import load_rig_config
from app.wiring import replay_rig, simulate_rig
from contract import topics as T
from contract.reader import EpisodeReader
from contract.samples import JpegImage
from contract.stereo import extrinsics
from contract.wrist_cube import DICTIONARY, WRIST_OFFSET_M, wrist_cube
from devices.clock import Clock, VirtualClock
from devices.config import (
    SimulationConfig,
    StereoConfig,
    TrackingCameraConfig,
)
from devices.real import OpenCVCamera
from devices.registry import DeviceContext, MissingDriver, make_device
from devices.replay import load_replay
from devices.sim import SimWorld
from devices.sim.devices import SimTrackingCamera
from devices.sim.geometry import matrix_from_quat
from devices.stereo_calibration import (
    stereo_pair,
)
from recorder.cache import Stamped
from recorder.timed import wait_until_ready
from recorder.tracking_monitor import TrackingMonitor
from tests.conftest import CONFIGS
from tests.helpers import ZED_CONF, error_of, line_of, rodrigues, virtual_recorder, write



def _camera(resolution=(2560, 720), **stereo) -> TrackingCameraConfig:
    return TrackingCameraConfig(name="tracking", resolution=resolution, stereo=StereoConfig(**stereo))


@pytest.fixture
def zed(tmp_path) -> Path:
    path = tmp_path / "SN12345678.conf"
    path.write_text(ZED_CONF)
    return path


# -- the simulated ZED Mini, recorded end to end -------------------------------------------------

STEREO_ROTATION = [0.004, -0.012, 0.003]
STEREO_TRANSLATION = [-0.063, 0.0008, -0.0015]


def _stereo_rig_text(data_root: Path) -> str:
    text = (CONFIGS / "sim-stereo.yaml").read_text()
    text = text.replace("data_root: ../data/sim-stereo", f"data_root: {data_root}")
    # Off-axis extrinsics and different right-eye intrinsics, so a mix-up of the eyes' conventions shows.
    return text.replace("    stereo: {}\n", f"""    stereo:
      right_intrinsics: {{fx: 880.0, fy: 881.0, cx: 630.0, cy: 365.0}}
      rotation: {STEREO_ROTATION}
      translation: {STEREO_TRANSLATION}
""")


@pytest.fixture(scope="module")
def stereo_episode(tmp_path_factory) -> tuple[Path, Path]:
    """One 1.5 s episode of the simulated stereo rig (virtual clock): (its file, the rig YAML)."""
    root = tmp_path_factory.mktemp("stereo")
    rig_path = write(root, _stereo_rig_text(root / "data"))
    manifests = simulate_rig(load_rig_config(rig_path), 1, 1.5)
    assert [m.status for m in manifests] == ["complete"]
    (episode,) = sorted((root / "data").glob("*/*.mcap"))
    return episode, rig_path


def _calibrations(reader: EpisodeReader):
    got = {m.topic: m.payload for m in reader.messages([T.TRACKING_CALIBRATION, T.TRACKING_CALIBRATION_RIGHT])}
    return got[T.TRACKING_CALIBRATION], got[T.TRACKING_CALIBRATION_RIGHT]


def test_the_simulated_zed_mini_records_side_by_side_frames_with_both_calibrations(stereo_episode):
    episode, _ = stereo_episode
    with EpisodeReader(episode, ground_truth=True) as r:
        counts = r.topic_counts()
        assert counts[T.TRACKING_CALIBRATION] == 1 and counts[T.TRACKING_CALIBRATION_RIGHT] == 1
        assert counts[T.TRACKING_IMAGE] == 90
        frame = cv2.imdecode(np.frombuffer(next(r.messages([T.TRACKING_IMAGE])).payload.data, np.uint8), 1)
        assert frame.shape == (720, 2560, 3)
        left, right = _calibrations(r)
        assert (left.width, left.height, right.width, right.height) == (1280, 720, 1280, 720)
        assert (left.frame_id, right.frame_id) == (T.TRACKING_FRAME, T.TRACKING_RIGHT_FRAME)
        R, t = extrinsics(left, right)
        np.testing.assert_allclose(R, rodrigues(STEREO_ROTATION), atol=1e-9)
        np.testing.assert_allclose(t, STEREO_TRANSLATION, atol=1e-9)
        np.testing.assert_allclose(left.K, [[896.0, 0, 639.5], [0, 896.0, 359.5], [0, 0, 1]])  # the default per eye
        np.testing.assert_allclose(right.K, [[880.0, 0, 630.0], [0, 881.0, 365.0], [0, 0, 1]])
        assert r.meta.devices["tracking"]["baseline_m"] == pytest.approx(np.linalg.norm(STEREO_TRANSLATION), abs=1e-6)
        assert r.meta.devices["tracking"]["stereo"] == "side_by_side"


def _detect(gray: np.ndarray) -> dict[int, np.ndarray]:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.minMarkerDistanceRate = 0.05
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(DICTIONARY), params)
    corners, ids, _ = detector.detectMarkers(gray)
    return {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}


def _facing(corners_3d: np.ndarray) -> float:
    """How squarely a marker (its corners in an eye's frame) faces that eye: cos of the view angle."""
    centre = corners_3d.mean(axis=0)
    normal = np.cross(corners_3d[1] - corners_3d[0], corners_3d[3] - corners_3d[0])
    return abs(float(normal @ centre)) / (np.linalg.norm(normal) * np.linalg.norm(centre))


def test_each_half_shows_the_cube_where_its_calibration_projects_the_true_pose(stereo_episode):
    episode, _ = stereo_episode
    cube = wrist_cube("right")
    errors: dict[str, list[float]] = {"left": [], "right": []}
    disparities = []
    with EpisodeReader(episode, ground_truth=True) as r:
        left, right = _calibrations(r)
        R_rl, t_rl = extrinsics(left, right)
        truth = {m.log_time_ns: m.payload for m in r.messages([T.sim_wrist_pose("right")])}
        for m in r.messages([T.TRACKING_IMAGE]):
            wrist = truth[m.log_time_ns]  # delivered in one reading with its frame
            gray = cv2.imdecode(np.frombuffer(m.payload.data, np.uint8), cv2.IMREAD_GRAYSCALE)
            R_c = matrix_from_quat(wrist.orientation)
            p_c = wrist.position - R_c @ np.asarray(WRIST_OFFSET_M)  # the cube from the wrist (axes kept)
            seen = {"left": _detect(gray[:, :1280]), "right": _detect(gray[:, 1280:])}
            for eye, calib in (("left", left), ("right", right)):
                for marker_id, corners in seen[eye].items():
                    x = cube.markers[marker_id].corners @ R_c.T + p_c  # the left eye's frame
                    if eye == "right":
                        x = x @ R_rl.T + t_rl
                    if _facing(x) < 0.3:  # a face seen edge-on: its detected corners are not sub-pixel
                        continue
                    uv = x[:, :2] / x[:, 2:] * np.diag(calib.K)[:2] + calib.K[:2, 2]
                    errors[eye] += np.linalg.norm(corners - uv, axis=1).tolist()
            for marker_id in seen["left"].keys() & seen["right"].keys():
                disparities.append(float(np.mean(seen["left"][marker_id][:, 0] - seen["right"][marker_id][:, 0])))
    assert len(errors["right"]) >= 80 and len(errors["left"]) >= 80, {k: len(v) for k, v in errors.items()}
    for eye, e in errors.items():
        # Per corner; ArUco now and then misplaces the one corner where two faces meet (the others
        # of that marker stay sub-pixel), hence the 98th percentile rather than the maximum.
        assert np.median(e) < 1.0 and np.percentile(e, 98) < 2.0, (eye, np.median(e), np.percentile(e, 98))
    # The right eye sees the cube shifted left (disparity = f * baseline / depth: tens of pixels here).
    assert min(disparities) > 20, disparities


def test_the_eyes_carry_different_sensor_noise_and_the_visibility_says_which_eye_sees_what():
    world = SimWorld(SimulationConfig(seed=3), ["right"])
    cfg = TrackingCameraConfig(name="tracking", resolution=(2560, 720), stereo=StereoConfig(translation=[-0.2, 0, 0]),
                               optical_blur_px=0.0, exposure_ms=0.0)
    cam = SimTrackingCamera(cfg, world, 0, ["right"])
    cam.occlude("right", False)
    frame, (rec,) = cam.render(2.0)
    assert frame.shape == (720, 2560, 3)
    assert rec["visible"] == bool(rec["faces"]) and set(rec["faces"]) == set(rec["faces_left"]) | set(rec["faces_right"])
    # The backdrop is one texture in both eyes, its noise is not: where no cube or hand is drawn
    # the halves differ only by each eye's sensor noise.
    clean = SimTrackingCamera(TrackingCameraConfig(name="t", resolution=(2560, 720), stereo=StereoConfig(),
                                                   noise_sigma=0.0, optical_blur_px=0.0), world, 0, [])
    flat, _ = clean.render(2.0)
    assert np.array_equal(flat[:, :1280], flat[:, 1280:])
    noisy = SimTrackingCamera(TrackingCameraConfig(name="t", resolution=(2560, 720), stereo=StereoConfig(),
                                                   noise_sigma=4.0, optical_blur_px=0.0), world, 0, [])
    both, _ = noisy.render(2.0)
    diff = both[:, :1280].astype(int) - both[:, 1280:].astype(int)
    assert 3.0 < diff.std() < 10.0  # two independent noises of sigma 4 per luma: about 4 * sqrt(2) per channel


def test_the_simulated_twin_renders_through_a_zed_file_and_publishes_it_undistorted(zed, caplog):
    cfg = TrackingCameraConfig(name="tracking", resolution=(2560, 720), stereo=StereoConfig(calibration_file=str(zed)))
    cam = SimTrackingCamera(cfg, SimWorld(SimulationConfig(), ["right"]), 0, ["right"])
    assert "renders without distortion" in caplog.text
    left, right = (r.payload for r in cam.latched())
    want_left, want_right = stereo_pair(cfg, undistorted=True)
    np.testing.assert_array_equal(left.P, want_left.P)
    np.testing.assert_array_equal(right.P, want_right.P)
    assert left.D == right.D == (0.0,) * 5
    np.testing.assert_allclose(cam.right_renderer.K, right.K)
    np.testing.assert_allclose(extrinsics(left, right)[1], [-0.0629713, 0.0000412, -0.0002172], atol=1e-9)


def test_a_stereo_camera_mounted_rotated_is_refused():
    world = SimWorld(SimulationConfig(), ["right"])
    cfg = TrackingCameraConfig(name="tracking", resolution=(2560, 720), rotation=180, stereo=StereoConfig())
    with pytest.raises(ValueError, match=r"tracking: a stereo camera cannot be mounted rotated \(rotation 180\)"):
        SimTrackingCamera(cfg, world, 0, ["right"])


def test_a_replay_of_a_stereo_episode_carries_both_calibrations(stereo_episode, tmp_path):
    episode, rig_path = stereo_episode
    replay = load_replay(episode)
    (tracking,) = [d for d in replay.devices(Clock()) if d.name == "tracking"]
    assert {T.TRACKING_CALIBRATION, T.TRACKING_CALIBRATION_RIGHT} <= {t.topic for t in tracking.topics()}
    rig = load_rig_config(rig_path, tmp_path / "again")
    assert [m.status for m in replay_rig(rig, replay, 1, 1.0)] == ["complete"]
    (again,) = sorted((tmp_path / "again").glob("*/*.mcap"))
    with EpisodeReader(episode) as r, EpisodeReader(again) as r2:
        for a, b in zip(_calibrations(r), _calibrations(r2)):
            assert a.frame_id == b.frame_id
            np.testing.assert_array_equal(a.P, b.P)
            np.testing.assert_array_equal(a.R, b.R)
        assert r2.topic_counts()[T.TRACKING_CALIBRATION_RIGHT] == 1


# -- the real adapter -----------------------------------------------------------------------------


def _jpeg_sequence(folder: Path, n: int = 3) -> str:
    """JPEG files standing in for a ZED Mini's side-by-side MJPG frames."""
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(n):
        img = rng.integers(0, 255, (720, 2560, 3), np.uint8)
        cv2.imwrite(str(folder / f"{k:04d}.jpg"), img)
    return str(folder / "%04d.jpg")


def test_the_real_stereo_camera_publishes_both_calibrations_and_the_frame_as_delivered(tmp_path, zed):
    cfg = TrackingCameraConfig(name="tracking", port=_jpeg_sequence(tmp_path / "frames"), resolution=(2560, 720),
                               stereo=StereoConfig(calibration_file=str(zed)))
    clock = VirtualClock()
    cam = make_device(cfg, DeviceContext(clock=clock, sides=("right",)))
    assert isinstance(cam, OpenCVCamera)
    assert {t.topic for t in cam.topics()} == {T.TRACKING_IMAGE, T.TRACKING_CALIBRATION, T.TRACKING_CALIBRATION_RIGHT}
    with clock.attached():
        cam.open()
        first = {r.topic: r for r in cam.read()}
        second = cam.read()
        cam.close()
    want_left, want_right = stereo_pair(cfg)  # the function the simulated twin publishes from, too
    for topic, want in ((T.TRACKING_CALIBRATION, want_left), (T.TRACKING_CALIBRATION_RIGHT, want_right)):
        got = first[topic]
        assert got.latched and got.payload.frame_id == want.frame_id
        np.testing.assert_array_equal(got.payload.P, want.P)
    assert first[T.TRACKING_IMAGE].payload.data == (tmp_path / "frames" / "0000.jpg").read_bytes()  # passthrough
    assert [r.topic for r in second] == [T.TRACKING_IMAGE]  # calibrations once per open
    facts = cam.describe()
    assert facts["stereo"] == "side_by_side" and facts["baseline_m"] == pytest.approx(0.062972, abs=1e-6)
    assert facts["calibration_file"] == "SN12345678.conf"


def test_a_real_stereo_camera_without_a_calibration_reports_why(tmp_path):
    ctx = DeviceContext(clock=Clock(), sides=("right",))
    cam = make_device(TrackingCameraConfig(name="tracking", port="x.avi", resolution=(2560, 720), stereo=StereoConfig()), ctx)
    assert isinstance(cam, MissingDriver)
    assert cam.reason.startswith("a real stereo tracking camera needs its calibration: tracking: a stereo camera "
                                 "needs intrinsics")
    broken = write(tmp_path, ZED_CONF.replace("fx=700.18", "fx=x"), "SN2.conf")
    cam = make_device(TrackingCameraConfig(name="tracking", port="x.avi", resolution=(2560, 720),
                                           stereo=StereoConfig(calibration_file=str(broken))), ctx)
    assert isinstance(cam, MissingDriver) and "[LEFT_CAM_HD] fx: not a number: 'x'" in cam.reason


# -- the live "cube seen" check on side-by-side frames ------------------------------------------


def _monitor_state(jpeg: bytes, stereo: bool):
    clock = VirtualClock()
    item = Stamped(T.TRACKING_IMAGE, JpegImage(jpeg, T.TRACKING_FRAME), 1, 1)
    with clock.attached():
        monitor = TrackingMonitor(lambda: item, ("right",), clock, stereo=stereo)
        monitor.start()
        clock.sleep(0.5)
        monitor.stop()
    return monitor.state()


def test_the_live_check_looks_at_both_eyes_with_full_frame_corners():
    world = SimWorld(SimulationConfig(seed=1), ["right"])
    cam = SimTrackingCamera(TrackingCameraConfig(name="tracking", resolution=(2560, 720), stereo=StereoConfig()),
                            world, 0, ["right"])
    cam.occlude("right", False)
    t = next(t for t in np.arange(0.0, 20.0, 0.25)
             if (rec := cam.render(t)[1][0])["faces_left"] and rec["faces_right"] and rec["faces_left"] == rec["faces_right"])
    frame, (rec,) = cam.render(t)
    ids = set(rec["faces_left"])
    state = _monitor_state(cv2.imencode(".jpg", frame)[1].tobytes(), stereo=True)
    # At half size an oblique face may be missed; what is found is the cube's, in both eyes.
    assert state.seen["right"] and set(state.markers["right"]) <= ids
    assert state.corners and state.corners_right and set(state.corners) | set(state.corners_right) <= ids
    for marker_id in set(state.corners) & set(state.corners_right):
        left, right = np.array(state.corners[marker_id]), np.array(state.corners_right[marker_id])
        assert left[:, 0].max() < 1280 <= right[:, 0].min()  # full-frame pixels: the right eye's half
        full = _detect(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)[:, 1280:])[marker_id] + [1280, 0]
        assert np.abs(right - full).max() < 3.0  # where a full-size detection puts them
    # Only the right eye sees the cube (the left half blanked): it still counts as seen.
    blanked = frame.copy()
    blanked[:, :1280] = 128
    state = _monitor_state(cv2.imencode(".jpg", blanked)[1].tobytes(), stereo=True)
    assert state.seen["right"] and state.corners == {} and state.corners_right


def test_the_recorder_checks_both_eyes_of_a_stereo_rig(tmp_path):
    rig = load_rig_config(CONFIGS / "sim-stereo.yaml", tmp_path / "data")
    with virtual_recorder(rig) as rec:
        assert wait_until_ready(rec, 10.0)
        cam = next(d for d in rec.devices if d.name == "tracking")
        cam.occlude("right", False)
        clock = rec.clock
        deadline = clock.mono_ns() + 5_000_000_000
        while not ((tr := rec.status().tracking) is not None and tr.corners_right) and clock.mono_ns() < deadline:
            clock.sleep(0.25)
        assert tr is not None and tr.seen["right"] and tr.corners_right, tr
        assert min(c[0] for corners in tr.corners_right.values() for c in corners) >= 1280


# -- the rig config -------------------------------------------------------------------------------


def _rig(tmp_path: Path, tracking: str) -> Path:
    text = (CONFIGS / "sim-stereo.yaml").read_text().replace("data_root: ../data/sim-stereo", "data_root: data")
    start = text.index("  - kind: tracking_camera")
    return write(tmp_path, text[:start] + tracking)


REAL_TRACKING = """\
  - kind: tracking_camera
    name: tracking
    port: /dev/v4l/by-id/usb-Stereolabs_ZED-M-video-index0
    resolution: [2560, 720]
    fps: 60
"""


def test_the_shipped_stereo_rig_loads_and_a_relative_zed_file_is_read_from_the_rig_folder(tmp_path, monkeypatch):
    rig = load_rig_config(CONFIGS / "sim-stereo.yaml")
    (tracking,) = [d for d in rig.devices if d.kind == "tracking_camera"]
    assert tracking.stereo is not None and tracking.resolution == (2560, 720) and tracking.fps == 60
    (tmp_path / "cal").mkdir()
    (tmp_path / "cal" / "SN12345678.conf").write_text(ZED_CONF)
    path = _rig(tmp_path, REAL_TRACKING + "    stereo:\n      calibration_file: cal/SN12345678.conf\n")
    monkeypatch.chdir(tmp_path / "cal")  # not the rig's folder: the path is still read from there
    rig = load_rig_config(path)
    (tracking,) = [d for d in rig.devices if d.kind == "tracking_camera"]
    assert tracking.stereo.calibration_file == str(tmp_path / "cal" / "SN12345678.conf")
    assert isinstance(make_device(tracking, DeviceContext(clock=Clock(), sides=("right",))), OpenCVCamera)


def _stereo_error(tmp_path: Path, tracking: str) -> str:
    return error_of(_rig(tmp_path, tracking))


@pytest.mark.parametrize("extra, field, message", [
    ("    rotation: 180\n    stereo: {}\n", "rotation", "a stereo camera must be mounted with rotation 0 (its eyes side by side), got 180"),
    ("    stereo:\n      translation: [-0.001, 0, 0]\n", "stereo.translation", "gives a 1 mm baseline: must be between 0.01 and 1 m (metres, right eye from left)"),
    ("    stereo:\n      translation: [-2.0, 0, 0]\n", "stereo.translation", "gives a 2000 mm baseline: must be between 0.01 and 1 m (metres, right eye from left)"),
    ("    stereo:\n      translation: [-0.063, 0]\n", "stereo.translation", "needs 3 numbers (x, y, z), got 2"),
    ("    stereo:\n      rotation: [0, 0.6, 0]\n", "stereo.rotation[1]", "must be between -0.5 and 0.5 rad (a Rodrigues vector), got 0.6"),
    ("    stereo:\n      right_intrinsics: {fx: 0, fy: 700, cx: 640, cy: 360}\n", "stereo.right_intrinsics.fx", "must be between 1 and 100000, got 0"),
    ("    stereo:\n      right_intrinsics: {fx: 700, fy: 700, cx: 640, cy: 360, distortion: [0, 0, 0]}\n",
     "stereo.right_intrinsics.distortion", "needs 4, 5, 8, 12 or 14 coefficients (as OpenCV), got 3"),
    ("    stereo:\n      layout: top_bottom\n", "stereo.layout", "expected one of 'side_by_side', got 'top_bottom'"),
    ("    intrinsics: {fx: 700, fy: 700, cx: 640, cy: 360}\n    stereo:\n      calibration_file: SN1.conf\n",
     "stereo.calibration_file", "gives both eyes' intrinsics: remove intrinsics (or calibration_file)"),
])
def test_stereo_config_errors_are_one_line_at_the_field(tmp_path, extra, field, message):
    got = _stereo_error(tmp_path, REAL_TRACKING + extra)
    assert f": devices[3].{field}: " in got and got.endswith(message), got


def test_an_odd_side_by_side_width_is_refused(tmp_path):
    got = _stereo_error(tmp_path, REAL_TRACKING.replace("[2560, 720]", "[2561, 720]") + "    stereo: {}\n")
    assert got.endswith("devices[3].resolution: a side-by-side stereo frame has an even width (two eyes), got 2561"), got


def test_a_missing_or_broken_zed_file_is_reported_at_config_load(tmp_path):
    tracking = REAL_TRACKING + "    stereo:\n      calibration_file: SN1.conf\n"
    got = _stereo_error(tmp_path, tracking)
    path = tmp_path / "rig.yaml"
    line = path.read_text().splitlines().index("      calibration_file: SN1.conf") + 1
    assert got == (f"{path}:{line}: devices[3].stereo.calibration_file: no such file: {tmp_path / 'SN1.conf'} "
                   "(the ZED SN<serial>.conf; a relative path is relative to this file's folder)")
    bad = ZED_CONF.replace("fx=699.52", "fx=699,52")
    (tmp_path / "SN1.conf").write_text(bad)
    got = error_of(path)
    conf_line = line_of(bad, "fx=699,52")
    assert got == (f"{path}:{line}: devices[3].stereo.calibration_file: {tmp_path / 'SN1.conf'}:{conf_line}: "
                   "[RIGHT_CAM_HD] fx: '699,52' has a decimal comma: write 699.52")
    (tmp_path / "SN1.conf").write_text(ZED_CONF)
    got = _stereo_error(tmp_path, tracking.replace("[2560, 720]", "[1280, 480]"))
    assert "a 640x480 eye is none of the ZED modes" in got
