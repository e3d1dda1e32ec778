"""Wrist tracking over both views of a side-by-side stereo tracking camera (trainer.process.tracking_stereo),
on frames rendered per eye with the simulated camera's blur, noise and JPEG, against the rendered truth."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.config import load_rig_config
from app.wiring import simulate_rig
from contract import topics
from contract.metadata import EpisodeMeta
from contract.reader import EpisodeReader
from contract.samples import CameraIntrinsics, JpegImage
from contract.stereo import stereo_calibrations
from contract.wrist_cube import WRIST_OFFSET_M, wrist_cube
from contract.writer import EpisodeFileWriter
from devices.config import SimulationConfig, TrackingCameraConfig
from devices.sim import CubeView, SimWorld, TrackingRenderer, encode_jpeg
from tests.conftest import CONFIGS
from trainer.process.align import nearest_within
from trainer.process.tracking import (
    CameraModel,
    Observation,
    StereoCameraModel,
    TrackingConfig,
    TrackingError,
    WristTracker,
    camera_from_reader,
    track_episode,
    track_reader,
)

W, H = 1280, 720  # per eye: a ZED Mini's HD mode
K = np.array([[700.0, 0.0, (W - 1) / 2.0], [0.0, 700.0, (H - 1) / 2.0], [0.0, 0.0, 1.0]])  # ZED Mini HD: fx ~ 700
R_RL = cv2.Rodrigues(np.array([0.002, -0.003, 0.001]))[0]  # a real pair is never exactly parallel
T_RL = np.array([-0.063, 0.0, 0.0])  # ZED Mini: 63 mm baseline, the right eye to the right
LEFT, RIGHT = stereo_calibrations((W, H), K, np.zeros(5), K, np.zeros(5), R_RL, T_RL)
STEREO = StereoCameraModel.from_calibrations(LEFT, RIGHT)
OFFSET = np.asarray(WRIST_OFFSET_M)
CAMERA = TrackingCameraConfig(name="tracking")  # the simulated camera's blur, noise and JPEG quality
# A fresh tracker finds a cube by a whole-frame search; at fx 700 a 1.5 m cube's markers (30 px) are
# below what the default half-resolution search sees, so these single-pose tests search at full size.
ACQUIRE = TrackingConfig(acquire_scale=1.0)


@pytest.fixture(scope="module")
def eyes() -> tuple[TrackingRenderer, TrackingRenderer]:
    return tuple(TrackingRenderer(W, H, K, seed=s, blur_px=CAMERA.optical_blur_px, noise_sigma=CAMERA.noise_sigma)
                 for s in (0, 1))


def _render(eyes, scene: dict[str, tuple[np.ndarray, np.ndarray]], key: int,
            hidden: tuple[bool, bool] = (False, False)) -> tuple[bytes, bytes, list, list]:
    """Side-by-side JPEG, the left eye's own JPEG, and what each eye shows per cube. scene: side ->
    cube pose in the left eye's frame; hidden: an occluder over the cubes in that eye."""
    images, seen = [], []
    for eye, renderer in enumerate(eyes):
        views = []
        for s, (R, p) in scene.items():
            pose = (R, p) if eye == 0 else STEREO.to_right(R, p)
            views.append(CubeView(wrist_cube(s), *pose, occluded=hidden[eye]))
        image, sn = renderer.render(views, noise_key=2 * key + eye)
        images.append(image)
        seen.append(sn)
    q = CAMERA.jpeg_quality
    return encode_jpeg(np.hstack(images), q), encode_jpeg(images[0], q), seen[0], seen[1]


def _errors(obs: Observation, R: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    """(wrist position error mm, rotation error deg) against a true cube pose (left eye's frame)."""
    return (float(np.linalg.norm(obs.p - (p + R @ OFFSET)) * 1000),
            float(np.degrees(Rotation.from_matrix(obs.R.T @ R).magnitude())))


def _poses(n: int, depths: tuple[float, float], seed: int, side: str = "right") -> list[tuple[np.ndarray, np.ndarray]]:
    """Cube orientations of the simulated scene (1-3 faces seen), moved along the line of sight to a
    depth drawn from `depths`."""
    world = SimWorld(SimulationConfig(seed=seed, occlusion_share=0.0, out_of_view_share=0.0), [side])
    rng = np.random.default_rng(seed)
    out = []
    for t in rng.uniform(0.0, 3000.0, n):
        R, p = world.cube_in_camera(side, t)
        out.append((R, p / p[2] * rng.uniform(*depths)))
    return out


def _track_pair(camera, first: bytes, second: bytes, side: str = "right") -> Observation | None:
    """As in an episode: a fresh tracker acquires the cube in one frame, the next is tracked from there."""
    tracker = WristTracker(camera, [side], ACQUIRE)
    tracker.track(first)
    return tracker.track(second)[side]


# ----- the camera model ---------------------------------------------------------------------------
def test_stereo_camera_model_from_the_calibrations():
    assert STEREO.delivered_size == (2 * W, H) and STEREO.eye_size == (W, H)
    np.testing.assert_allclose(STEREO.R_rl, R_RL, atol=1e-9)
    np.testing.assert_allclose(STEREO.t_rl, T_RL, atol=1e-9)
    assert STEREO.baseline_m == pytest.approx(0.063)
    np.testing.assert_allclose(STEREO.left.K, K)
    R, t = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix(), np.array([0.1, -0.05, 0.9])
    back = STEREO.to_left(*STEREO.to_right(R, t))
    np.testing.assert_allclose(back[0], R, atol=1e-12)
    np.testing.assert_allclose(back[1], t, atol=1e-12)


def test_unusable_stereo_calibrations_are_clear_errors():
    mono_right = CameraIntrinsics(W, H, K, (0.0,) * 5, topics.TRACKING_RIGHT_FRAME)  # no R, P: not a pair
    with pytest.raises(TrackingError, match="stereo calibration is unusable"):
        StereoCameraModel.from_calibrations(LEFT, mono_right)
    small = CameraIntrinsics(W // 2, H // 2, RIGHT.K, RIGHT.D, RIGHT.frame_id, R=RIGHT.R, P=RIGHT.P)
    with pytest.raises(TrackingError, match="eyes differ in size"):
        StereoCameraModel.from_calibrations(LEFT, small)
    with pytest.raises(TrackingError, match="unrotated"):
        StereoCameraModel.from_calibrations(LEFT, RIGHT, rotation=180)


# ----- accuracy ---------------------------------------------------------------------------------------
def test_stereo_is_more_accurate_than_the_left_eye_alone_at_1_to_1_5_m(eyes):
    stereo, mono, views = [], [], []
    poses = _poses(48, (1.0, 1.5), seed=21)
    for k, (R, p) in enumerate(poses):
        a = _render(eyes, {"right": (R, p)}, 2 * k)
        b = _render(eyes, {"right": (R, p)}, 2 * k + 1)
        s = _track_pair(STEREO, a[0], b[0])
        m = _track_pair(STEREO.left, a[1], b[1])  # the left half of the same frames, mono path
        if s is not None and m is not None:
            stereo.append(_errors(s, R, p))
            mono.append(_errors(m, R, p))
            views.append(s.n_views)
    n = len(stereo)
    assert n >= 0.95 * len(poses), f"both tracked only {n} of {len(poses)} poses"
    assert np.mean(np.array(views) == 2) > 0.9  # the cube is in both eyes: the pose rests on both
    (s_pos, s_rot), (m_pos, m_rot) = np.array(stereo).T, np.array(mono).T
    msg = (f"{n} poses: stereo pos median {np.median(s_pos):.2f} p95 {np.percentile(s_pos, 95):.2f} mm, rot median "
           f"{np.median(s_rot):.3f} deg; mono {np.median(m_pos):.2f} / {np.percentile(m_pos, 95):.2f} mm, "
           f"{np.median(m_rot):.3f} deg")
    assert np.median(s_pos) < 0.85 * np.median(m_pos), msg
    assert np.percentile(s_pos, 95) < 0.85 * np.percentile(m_pos, 95), msg
    assert np.median(s_rot) < np.median(m_rot), msg
    assert np.median(s_pos) < 1.5 and np.median(s_rot) < 0.3, msg  # and close to the truth in itself


def test_a_cube_hidden_from_one_eye_is_tracked_by_the_other(eyes):
    for k, (R, p) in enumerate(_poses(8, (0.6, 1.0), seed=4)):
        for hidden, eye in (((False, True), 0), ((True, False), 1)):
            a = _render(eyes, {"right": (R, p)}, 2 * k, hidden)
            b = _render(eyes, {"right": (R, p)}, 2 * k + 1, hidden)
            seen = (b[2][0], b[3][0])
            assert not seen[1 - eye].visible and seen[eye].visible
            obs = _track_pair(STEREO, a[0], b[0])
            assert obs is not None and obs.n_views == 1, (k, eye)
            pos, rot = _errors(obs, R, p)  # the right eye's pose comes back in the left eye's frame
            assert pos < 5.0 and rot < 1.5, (k, eye, pos, rot)


def test_an_episode_moving_out_of_one_eye_and_two_cubes(eyes):
    # Both cubes at 0.55 m; the right hand's cube slides to the left image edge and beyond (6 px a
    # frame), leaving the right eye's view first (it sees the cube 80 px further left).
    world = SimWorld(SimulationConfig(seed=8, occlusion_share=0.0, out_of_view_share=0.0), ["left", "right"])
    frames, truth, seen_by = [], [], []
    for k in range(40):
        scene = {}
        for s, x in (("left", 0.15), ("right", -0.35 - 0.0045 * k)):
            R, _ = world.cube_in_camera(s, 30.0 + k / 60.0)
            scene[s] = (R, np.array([x, 0.02, 0.55]))
        jpeg, _, seen_l, seen_r = _render(eyes, scene, 100 + k)
        frames.append((int(k * 1e9 / 60), jpeg))
        truth.append(scene)
        seen_by.append({s: (seen_l[i].visible, seen_r[i].visible) for i, s in enumerate(scene)})
    tracks = track_episode(frames, STEREO, ["left", "right"])
    for s in ("left", "right"):
        tr = tracks[s]
        in_left = np.array([v[s][0] for v in seen_by])
        in_both = np.array([v[s][0] and v[s][1] for v in seen_by])
        assert tr.valid[in_left].mean() > 0.95, s
        assert (tr.n_views[tr.valid & in_both] == 2).mean() > 0.9, s
        errs = [_errors(Observation(Rotation.from_quat(tr.quat[k]).as_matrix(), tr.p[k], 0, 0, 0.0), *truth[k][s])
                for k in np.flatnonzero(tr.valid)]
        assert np.median(np.array(errs)[:, 0]) < 1.0 and np.max(np.array(errs)[:, 0]) < 5.0, s
    right = tracks["right"]
    only_left = np.array([v["right"][0] and not v["right"][1] for v in seen_by])
    assert only_left.sum() >= 5  # the scene does take the cube out of the right eye
    assert right.valid[only_left].all() and (right.n_views[only_left] == 1).all()


# ----- episodes -----------------------------------------------------------------------------------------
def _write_episode(path: Path, frames: list[bytes], calibrations: list[tuple[str, CameraIntrinsics]]) -> Path:
    meta = EpisodeMeta(episode_id="rig-20260101T000000Z-001", embodiment="human", sides=("right",), task="pour",
                       devices={"tracking": {"kind": "tracking_camera", "fps": 60.0, "rotation": 0}})
    w = EpisodeFileWriter(path, meta)
    t0 = 1_000_000_000
    for topic, calib in calibrations:
        w.write(topic, calib, t0, t0)
    for k, jpeg in enumerate(frames):
        t = t0 + int(k * 1e9 / 60)
        w.write(topics.TRACKING_IMAGE, JpegImage(jpeg, topics.TRACKING_FRAME), t, t)
    w.finish(len(frames) / 60)
    return path


def test_track_reader_on_stereo_and_mono_files(tmp_path, eyes):
    poses = _poses(12, (0.7, 1.2), seed=9)
    rendered = [_render(eyes, {"right": pose}, k) for k, pose in enumerate(poses)]
    stereo_path = _write_episode(tmp_path / "stereo.mcap", [r[0] for r in rendered],
                                 [(topics.TRACKING_CALIBRATION, LEFT), (topics.TRACKING_CALIBRATION_RIGHT, RIGHT)])
    mono = CameraIntrinsics(W, H, K, (0.0,) * 5, topics.TRACKING_FRAME)
    mono_path = _write_episode(tmp_path / "mono.mcap", [r[1] for r in rendered], [(topics.TRACKING_CALIBRATION, mono)])
    results = {}
    for name, path in (("stereo", stereo_path), ("mono", mono_path)):
        with EpisodeReader(path) as reader:
            camera = camera_from_reader(reader)
            assert isinstance(camera, StereoCameraModel if name == "stereo" else CameraModel)
            # The poses jump between unrelated scenes: search the whole frame each time, reject no run.
            config = TrackingConfig(acquire_scale=1.0, full_search_every=1, max_jump_run=0)
            results[name] = track_reader(reader, ["right"], config)["right"]
    s, m = results["stereo"], results["mono"]
    assert s.valid.sum() >= 11 and m.valid.sum() >= 11
    np.testing.assert_allclose(s.t_ns, m.t_ns)
    assert (s.n_views[s.valid] == 2).mean() > 0.9 and (m.n_views[m.valid] == 1).all()
    for tr in (s, m):
        errs = [_errors(Observation(Rotation.from_quat(tr.quat[k]).as_matrix(), tr.p[k], 0, 0, 0.0), *poses[k])
                for k in np.flatnonzero(tr.valid)]
        assert np.median(np.array(errs)[:, 0]) < 1.5


def test_frames_not_matching_the_stereo_calibration_are_a_clear_error(tmp_path, eyes):
    rendered = [_render(eyes, {"right": pose}, k) for k, pose in enumerate(_poses(2, (0.7, 1.0), seed=2))]
    # Calibrated for 640x360 eyes, but the frames are two 1280x720 eyes side by side.
    K_half = np.diag([0.5, 0.5, 1.0]) @ K
    half_l, half_r = stereo_calibrations((W // 2, H // 2), K_half, np.zeros(5), K_half, np.zeros(5), R_RL, T_RL)
    path = _write_episode(tmp_path / "wrong.mcap", [r[0] for r in rendered],
                          [(topics.TRACKING_CALIBRATION, half_l), (topics.TRACKING_CALIBRATION_RIGHT, half_r)])
    with EpisodeReader(path) as reader, pytest.raises(TrackingError) as info:
        track_reader(reader, ["right"])
    message = str(info.value)
    assert "2560x720" in message and "two 640x360 eyes" in message and "\n" not in message
    # Side-by-side frames recorded with only the left eye's calibration: the message says what is missing.
    path = _write_episode(tmp_path / "no_right.mcap", [r[0] for r in rendered], [(topics.TRACKING_CALIBRATION, LEFT)])
    with EpisodeReader(path) as reader, pytest.raises(TrackingError, match="calibration_right"):
        track_reader(reader, ["right"])
    # The right eye's calibration must describe a pair (a mono calibration on its topic is refused).
    mono_right = CameraIntrinsics(W, H, K, (0.0,) * 5, topics.TRACKING_RIGHT_FRAME)
    path = _write_episode(tmp_path / "mono_right.mcap", [r[0] for r in rendered],
                          [(topics.TRACKING_CALIBRATION, LEFT), (topics.TRACKING_CALIBRATION_RIGHT, mono_right)])
    with EpisodeReader(path) as reader, pytest.raises(TrackingError, match="unusable"):
        track_reader(reader, ["right"])


# ----- end to end: the simulated ZED Mini rig ---------------------------------------------------------
def test_simulated_stereo_episode_matches_ground_truth(tmp_path):
    rig = load_rig_config(CONFIGS / "sim-stereo.yaml", tmp_path / "data")
    rig.simulation.seed = 5
    rig.simulation.occlusion_share = 0.2
    simulate_rig(rig, episodes=1, duration_s=4.0)
    (path,) = sorted((tmp_path / "data").glob("*/*.mcap"))
    with EpisodeReader(path, ground_truth=True) as reader:
        camera = camera_from_reader(reader)
        assert isinstance(camera, StereoCameraModel) and camera.delivered_size == (2560, 720)
        assert camera.baseline_m == pytest.approx(0.063)
        track = track_reader(reader, ["right"], TrackingConfig())["right"]
        gt_t = np.array([m.publish_time_ns for m in reader.messages([topics.sim_wrist_pose("right")])], np.int64)
        gt = [m.payload for m in reader.messages([topics.sim_wrist_pose("right")])]
        seen = [m.payload.data for m in reader.messages([topics.sim_cube_visibility("right")])]
    idx, near = nearest_within(gt_t, track.t_ns, 5_000_000)  # truth stamped within 5 ms of each frame
    assert len(track.t_ns) >= 200 and near.all()
    visible = np.array([seen[j]["visible"] for j in idx], bool)  # in either eye
    occluded = np.array([seen[j]["occluded"] for j in idx], bool)
    in_both = np.array([bool(seen[j]["faces_left"]) and bool(seen[j]["faces_right"]) for j in idx])
    assert occluded.sum() >= 20 and not track.valid[occluded].any()  # never a pose of a hidden cube
    assert not (track.valid & ~visible).any() and track.valid.sum() >= 0.97 * visible.sum()
    assert (track.n_views[track.valid & in_both] == 2).mean() > 0.9
    use = np.flatnonzero(track.valid)
    p_true = np.array([gt[j].position for j in idx[use]])
    q_true = np.array([gt[j].orientation for j in idx[use]])
    trans = np.linalg.norm(track.p[use] - p_true, axis=1) * 1000
    rot = np.degrees((Rotation.from_quat(track.quat[use]).inv() * Rotation.from_quat(q_true)).magnitude())
    figures = (len(use), np.median(trans), np.percentile(trans, 95))
    assert np.median(trans) < 1.0 and np.percentile(trans, 95) < 3.0, figures
    assert np.median(rot) < 0.3, (len(use), np.median(rot))
