"""`dexwild calibrate`, devices/calibration.py and devices/stereo_calibrate.py on rendered ChArUco
views of a known camera (mono) and of a known side-by-side stereo pair.

The renderer: the board's image (OpenCV's own generateImage) is mapped into a 1280x720 pinhole camera
with K = [900 0 640; 0 900 360] and a known radial distortion, by one remap per view: every camera
pixel is undistorted (cv2.undistortPoints, so the distortion is OpenCV's own model exactly), then
taken through the inverse board-to-camera homography into the board image. Then lens blur and noise.
The stereo pair renders the same board pose through two such cameras (the right one at a known R, T
from the left) and puts the two images side by side, as a ZED Mini delivers them.
"""
from __future__ import annotations

import math
import re

import cv2
import numpy as np
import pytest
import yaml

from app.calibrate import detect_all, intrinsics_yaml, read_frames
from app.config import load_rig_config
from contract import topics
from contract.metadata import EpisodeMeta
from contract.samples import JpegImage
from contract.stereo import extrinsics
from contract.writer import EpisodeFileWriter
from devices.calibration import (
    BoardDetector,
    BoardSpec,
    CalibrationRefused,
    Detection,
    Gates,
    board_image,
    calibrate_view,
    coverage,
    make_board,
    side_by_side_halves,
    tilt_deg,
)
from devices.stereo_calibrate import StereoGates, calibrate_stereo, detect_pair
from devices.stereo_calibration import stereo_pair
from tests.conftest import CONFIGS
from tests.helpers import dexwild

W, H = 1280, 720
K = np.array([[900.0, 0.0, 640.0], [0.0, 900.0, 360.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.12, 0.08, 0.0, 0.0, 0.0])
SPEC = BoardSpec(squares_x=7, squares_y=5, square_m=0.04, marker_m=0.03)  # 28 x 20 cm
TEX_PX = 60  # board-image pixels per square
BOARD_ARGS = ["--squares-x", "7", "--squares-y", "5", "--square", "0.04", "--marker", "0.03"]


class Camera:
    """Renders a board at given poses through a camera matrix and distortion (default K and DIST)."""

    def __init__(self, spec: BoardSpec = SPEC, seed: int = 0, K: np.ndarray = K, dist: np.ndarray = DIST,
                 size: tuple[int, int] = (W, H)) -> None:
        self.spec, self.K, self.size = spec, K, size
        self.texture = make_board(spec).generateImage((spec.squares_x * TEX_PX, spec.squares_y * TEX_PX), marginSize=0)
        gx, gy = np.meshgrid(np.arange(size[0], dtype=np.float32), np.arange(size[1], dtype=np.float32))
        pixels = np.stack([gx, gy], -1).reshape(-1, 1, 2)
        self.ideal = cv2.undistortPoints(pixels, K, dist, P=K).astype(np.float32)  # where each pixel looks
        # Board metres -> board-image pixels: a square edge at k * square lies at pixel k * TEX_PX - 0.5.
        self.to_texture = np.array([[TEX_PX / spec.square_m, 0, -0.5], [0, TEX_PX / spec.square_m, -0.5], [0, 0, 1]])
        self.rng = np.random.default_rng(seed)

    def pose(self, u: float, v: float, depth: float, tilt_x: float, tilt_y: float, roll: float):
        """The board's centre seen at pixel (u, v) at `depth` m, tilted (degrees) about x and y."""
        R = cv2.Rodrigues(np.radians([tilt_x, tilt_y, 0.0]))[0] @ cv2.Rodrigues(np.radians([0.0, 0.0, roll]))[0]
        K = self.K
        centre = np.array([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth])
        half = np.array([self.spec.squares_x * self.spec.square_m / 2, self.spec.squares_y * self.spec.square_m / 2, 0])
        return R, centre - R @ half

    def render(self, u: float, v: float, depth: float, tilt_x: float, tilt_y: float, roll: float = 0.0) -> np.ndarray:
        return self.render_pose(*self.pose(u, v, depth, tilt_x, tilt_y, roll))

    def render_pose(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The board with board-to-camera rotation R and translation t (metres)."""
        board_to_pixel = self.K @ np.column_stack([R[:, 0], R[:, 1], t])
        maps = cv2.perspectiveTransform(self.ideal, self.to_texture @ np.linalg.inv(board_to_pixel))
        img = cv2.remap(self.texture, maps.reshape(self.size[1], self.size[0], 2), None, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=150)
        img = cv2.GaussianBlur(img, (0, 0), 0.7).astype(np.float32)
        img += self.rng.standard_normal(img.shape, dtype=np.float32) * 2.0
        return np.clip(img, 0, 255).astype(np.uint8)


class StereoCamera:
    """Two Cameras, the right one at x_right = R @ x_left + T: renders left|right side by side."""

    def __init__(self, K1, D1, K2, D2, R, T, size: tuple[int, int] = (W, H), seed: int = 0) -> None:
        self.left = Camera(seed=seed, K=K1, dist=D1, size=size)
        self.right = Camera(seed=seed + 1, K=K2, dist=D2, size=size)
        self.R, self.T = R, T

    def render(self, u: float, v: float, depth: float, tilt_x: float, tilt_y: float, roll: float = 0.0) -> np.ndarray:
        R, t = self.left.pose(u, v, depth, tilt_x, tilt_y, roll)  # placed as the left eye sees it
        return np.hstack([self.left.render_pose(R, t), self.right.render_pose(self.R @ R, self.R @ t + self.T)])


def _views(cam: Camera, n: int, seed: int, where=((100, 1180), (80, 640)), depth=(0.4, 1.0),
           tilt: float = 45.0) -> list[np.ndarray]:
    """n views: the board's centre spread over `where` (x range, y range) on a jittered grid."""
    rng = np.random.default_rng(seed)
    (x0, x1), (y0, y1) = where
    cols = math.ceil(math.sqrt(n * 16 / 9))
    out = []
    for i in range(n):
        gx, gy = i % cols, (i // cols) % max(1, math.ceil(n / cols))
        rows = max(1, math.ceil(n / cols))
        u = x0 + (x1 - x0) * (gx + rng.uniform(0.2, 0.8)) / cols
        v = y0 + (y1 - y0) * (gy + rng.uniform(0.2, 0.8)) / rows
        out.append(cam.render(u, v, rng.uniform(*depth), rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt),
                              rng.uniform(-20, 20)))
    return out


def _detect(images: list[np.ndarray], spec: BoardSpec = SPEC) -> list[Detection]:
    detector = BoardDetector(spec)
    return [detector.detect(img, i) for i, img in enumerate(images)]


@pytest.fixture(scope="module")
def good_images() -> list[np.ndarray]:
    return _views(Camera(seed=1), 22, seed=2)


@pytest.fixture(scope="module")
def good(good_images) -> list[Detection]:
    return _detect(good_images)


# ---- what the calibration recovers -----------------------------------------------------------
def test_recovers_the_known_camera_from_rendered_views(good) -> None:
    r = calibrate_view(good, SPEC, (W, H))
    assert r.fx == pytest.approx(900, rel=0.005) and r.fy == pytest.approx(900, rel=0.005)
    assert abs(r.cx - 640) < 3 and abs(r.cy - 360) < 3
    assert r.distortion[0] == pytest.approx(DIST[0], abs=0.02)
    assert r.rms_px < 0.5 and r.coverage >= 0.6 and r.views >= 15
    assert sum(t > 20 for t in r.tilts_deg) >= 3 and max(r.tilts_deg) < 70
    # The radial distortion, in pixels out to the image's side edge (normalized radius 0.6): about
    # -18 px there; k1 k2 k3 trade off among themselves, the displacement they make must not.
    def radial_px(k: np.ndarray, radius: np.ndarray) -> np.ndarray:
        r2 = radius**2
        return 900 * radius * (k[0] * r2 + k[1] * r2**2 + k[4] * r2**3)

    radius = np.linspace(0.1, 0.6, 11)
    assert np.abs(radial_px(r.distortion, radius) - radial_px(DIST, radius)).max() < 1.0


def test_the_written_block_pastes_into_the_rig_yaml(good, tmp_path) -> None:
    r = calibrate_view(good, SPEC, (W, H))
    rig_path = _rig(tmp_path)
    cam = next(d for d in load_rig_config(rig_path).devices if d.name == "tracking")
    text = intrinsics_yaml(r, cam, SPEC, Gates(), 22, "frames/")
    assert "RMS reprojection error" in text and "7x5 squares" in text and "views tilted" in text
    assert yaml.safe_load(text)["intrinsics"]["fx"] == pytest.approx(r.fx, abs=1e-3)
    # Pasted as the docs say: indented under the device (the last one in the file).
    rig_path.write_text(rig_path.read_text() + "".join("    " + line + "\n" for line in text.splitlines()))
    pasted = next(d for d in load_rig_config(rig_path).devices if d.name == "tracking").intrinsics
    assert (pasted.fx, pasted.cy) == (pytest.approx(r.fx, abs=1e-3), pytest.approx(r.cy, abs=1e-3))
    assert pasted.distortion == pytest.approx(r.distortion.tolist(), abs=1e-8)


# ---- refusals --------------------------------------------------------------------------------
def _refusal(detections: list[Detection], gates: Gates = Gates()) -> str:
    with pytest.raises(CalibrationRefused) as info:
        calibrate_view(detections, SPEC, (W, H), gates)
    message = str(info.value)
    assert "\n" not in message and ": " in message  # one line: what is wrong, then what to do
    return message


def test_too_few_views_are_refused(good) -> None:
    assert "only 8 views with >= 8 corners" in _refusal(good[:8])


def test_views_all_in_one_corner_are_refused() -> None:
    images = _views(Camera(seed=3), 16, seed=4, where=((160, 480), (100, 260)), depth=(0.9, 1.0), tilt=30)
    detections = _detect(images)
    assert sum(d.corners >= 8 for d in detections) >= 15  # enough views: coverage is what fails
    message = _refusal(detections)
    assert "cover 25% of the image" in message and "bottom right corners" in message


def test_views_without_tilt_are_refused() -> None:
    images = _views(Camera(seed=5), 16, seed=6, tilt=2)
    message = _refusal(_detect(images))
    assert "tilted" in message


def test_the_wrong_board_is_refused() -> None:
    other = BoardSpec(squares_x=7, squares_y=5, square_m=0.04, marker_m=0.03, dictionary="DICT_4X4_50")
    images = _views(Camera(other, seed=7), 4, seed=8)
    assert "no ChArUco board found in 4 frames" in _refusal(_detect(images))
    # Our markers, but a board of another size: markers are found, its corners are not ours.
    smaller = BoardSpec(squares_x=5, squares_y=4, square_m=0.04, marker_m=0.03)
    images = _views(Camera(smaller, seed=7), 4, seed=8)
    assert "ArUco markers found but no ChArUco corners" in _refusal(_detect(images))


def test_a_high_reprojection_error_is_refused(good) -> None:
    rng = np.random.default_rng(9)
    noisy = [Detection(d.index, d.ids, d.object_points, d.image_points + rng.normal(0, 2.0, d.image_points.shape)
                       .astype(np.float32), d.markers) for d in good]
    assert "RMS reprojection error" in _refusal(noisy)
    assert "RMS" not in _refusal(noisy, Gates(max_rms_px=10.0, max_focal_std=1e-5))
    assert "focal length is uncertain" in _refusal(noisy, Gates(max_rms_px=10.0, max_focal_std=1e-5))


# ---- pieces ----------------------------------------------------------------------------------
def test_tilt_and_coverage_measures() -> None:
    assert tilt_deg(np.radians([30.0, 0.0, 0.0])) == pytest.approx(30.0)
    assert tilt_deg(np.radians([0.0, 0.0, 80.0])) == pytest.approx(0.0, abs=1e-9)  # roll is not tilt
    corner = Detection(0, np.arange(2), np.zeros((2, 3), np.float32), np.array([[5, 5], [W - 1, H - 1]], np.float32), 2)
    share, counts = coverage([corner], (W, H), 4)
    assert share == 2 / 16 and counts[0, 0] == 1 and counts[3, 3] == 1


def test_side_by_side_frame_splits_into_two_views() -> None:
    frame = np.zeros((720, 2560), np.uint8)
    frame[:, 1280:] = 1
    left, right = side_by_side_halves(frame)
    assert left.shape == right.shape == (720, 1280) and left.max() == 0 and right.min() == 1
    with pytest.raises(ValueError):
        side_by_side_halves(np.zeros((4, 5), np.uint8))


def test_board_spec_is_validated() -> None:
    with pytest.raises(ValueError, match="below the square"):
        BoardSpec(square_m=0.02, marker_m=0.03).validate()
    with pytest.raises(ValueError, match="needs 55 markers"):
        BoardSpec(squares_x=11, squares_y=10, dictionary="DICT_4X4_50").validate()
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        BoardSpec(dictionary="DICT_9X9_1").validate()
    img = board_image(SPEC, dpi=300)  # 28 cm at 300 dpi + 5 mm margins
    assert img.shape[1] == round(0.28 * 300 / 0.0254) + 2 * round(0.005 * 300 / 0.0254)


def test_reads_an_episode_and_a_video(good_images, tmp_path) -> None:
    meta = EpisodeMeta(episode_id="rig-20260101T000000Z-001", embodiment="human", sides=("right",), task="calib")
    episode = tmp_path / "ep.mcap"
    writer = EpisodeFileWriter(episode, meta)
    for i, img in enumerate(good_images):
        writer.write(topics.TRACKING_IMAGE, JpegImage(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1]
                                                      .tobytes(), topics.TRACKING_FRAME), i * 10**8, i * 10**8)
    writer.finish(2.2)
    frames, video = read_frames(str(episode), topics.TRACKING_IMAGE)
    detections, looked = detect_all(frames, BoardDetector(SPEC), 1, (W, H), "tracking")
    assert video and looked == 22
    assert calibrate_view(detections, SPEC, (W, H)).fx == pytest.approx(900, rel=0.005)

    path = tmp_path / "v.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (W, H), isColor=False)
    for img in good_images[:6]:
        out.write(img)
    out.release()
    frames, video = read_frames(str(path), topics.TRACKING_IMAGE)
    detections, looked = detect_all(frames, BoardDetector(SPEC), 2, (W, H), "tracking")
    assert video and looked == 3 and [d.index for d in detections] == [0, 2, 4]
    with pytest.raises(CalibrationRefused, match="records at 640x480"):
        detect_all(read_frames(str(path), "")[0], BoardDetector(SPEC), 1, (640, 480), "tracking")


# ---- the command -----------------------------------------------------------------------------
def _rig(tmp_path):
    text = (CONFIGS / "sim-single.yaml").read_text().replace("data_root: ../data/sim-single", "data_root: data")
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    return path


def test_command_writes_the_intrinsics_from_an_image_folder(good_images, tmp_path) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, img in enumerate(good_images):
        cv2.imwrite(str(folder / f"{i:03d}.png"), img)
    out = tmp_path / "tracking.yaml"
    r = dexwild("calibrate", "--config", str(_rig(tmp_path)), "--camera", "tracking", "--input", str(folder),
                "--out", str(out), *BOARD_ARGS)
    assert r.returncode == 0, r.stderr
    assert "wrote" in r.stdout and "RMS" in r.stdout
    block = yaml.safe_load(out.read_text())["intrinsics"]
    assert block["fx"] == pytest.approx(900, rel=0.005) and abs(block["cx"] - 640) < 3
    assert len(block["distortion"]) == 5

    # Too few views: refused in one line, nothing written; a camera not in the rig: a usage error.
    for p in sorted(folder.iterdir())[6:]:
        p.unlink()
    refused = tmp_path / "refused.yaml"
    r = dexwild("calibrate", "--config", str(_rig(tmp_path)), "--camera", "tracking", "--input",
                str(folder / "*.png"), "--out", str(refused), *BOARD_ARGS)
    assert r.returncode == 1 and not refused.exists()
    assert r.stderr.count("\n") == 1 and "calibration refused: only 6 views" in r.stderr
    r = dexwild("calibrate", "--config", str(_rig(tmp_path)), "--camera", "nope", "--input", str(folder))
    assert r.returncode == 2 and "no camera named 'nope'" in r.stderr and "tracking" in r.stderr


# ---- a side-by-side stereo camera ------------------------------------------------------------
# A ZED Mini-like pair at 1280x720 per eye: fx ~700 (85 deg across), 63 mm baseline, eyes ~1 deg apart.
K1 = np.array([[700.0, 0.0, 640.0], [0.0, 700.0, 360.0], [0.0, 0.0, 1.0]])
K2 = np.array([[704.0, 0.0, 634.0], [0.0, 703.0, 363.0], [0.0, 0.0, 1.0]])
D1, D2 = np.array([-0.08, 0.03, 0.0, 0.0, 0.0]), np.array([-0.07, 0.025, 0.0, 0.0, 0.0])
R_LR = cv2.Rodrigues(np.radians([0.4, -0.8, 0.3]))[0]
T_LR = np.array([-0.063, 0.0004, -0.0006])  # x_right = R_LR @ x_left + T_LR: the right eye 63 mm to the right


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return math.degrees(float(np.linalg.norm(cv2.Rodrigues(Ra @ Rb.T)[0])))


@pytest.fixture(scope="module")
def stereo_frames() -> list[np.ndarray]:
    # 40 views (fewer leave the principal points, and so the eyes' rotation, ~0.2 deg uncertain),
    # closer than the mono ones so that the board fills more of the wider view.
    cam = StereoCamera(K1, D1, K2, D2, R_LR, T_LR, seed=1)
    return _views(cam, 40, seed=2, where=((150, 1180), (80, 640)), depth=(0.35, 0.8))


def _detect_pairs(frames: list[np.ndarray]) -> tuple[list[Detection], list[Detection]]:
    detector = BoardDetector(SPEC)
    left, right = zip(*(detect_pair(detector, f, i) for i, f in enumerate(frames)))
    return list(left), list(right)


@pytest.fixture(scope="module")
def stereo_pairs(stereo_frames) -> tuple[list[Detection], list[Detection]]:
    return _detect_pairs(stereo_frames)


def test_recovers_the_known_stereo_pair(stereo_pairs) -> None:
    r = calibrate_stereo(*stereo_pairs, SPEC, (W, H))
    assert r.left.fx == pytest.approx(700, rel=0.005) and r.left.fy == pytest.approx(700, rel=0.005)
    assert r.right.fx == pytest.approx(704, rel=0.005) and r.right.fy == pytest.approx(703, rel=0.005)
    assert r.baseline_m == pytest.approx(np.linalg.norm(T_LR), rel=0.005)
    assert _angle_deg(r.R, R_LR) < 0.2 and r.rotation_deg == pytest.approx(_angle_deg(R_LR, np.eye(3)), abs=0.2)
    assert r.rms_px < 0.5 and r.vertical_rms_px < 0.35 and r.views >= 30
    R, t = extrinsics(*r.calibrations())  # the calibration messages an episode would carry
    assert np.allclose(R, r.R, atol=1e-9) and np.allclose(t, r.T, atol=1e-9)


def _stereo_refusal(left: list[Detection], right: list[Detection], spec: BoardSpec = SPEC, **gates) -> str:
    with pytest.raises(CalibrationRefused) as info:
        calibrate_stereo(left, right, spec, (W, H), stereo=StereoGates(**gates))
    message = str(info.value)
    assert "\n" not in message and ": " in message
    return message


def test_stereo_refusals(stereo_pairs) -> None:
    left, right = stereo_pairs
    empty = Detection(0, np.zeros(0, np.int32), np.zeros((0, 3), np.float32), np.zeros((0, 2), np.float32), 0)
    # Each eye sees the board in 24 frames, but both together in at most 8 (of 40).
    message = _stereo_refusal(left[:24] + [empty] * 16, [empty] * 16 + right[16:])
    assert re.match(r"only [0-8] frames show >= 8 of the same corners in both halves, need 10: ", message)
    # An eye's own gates come first, naming the eye.
    assert _stereo_refusal(left, right[:8] + [empty] * 32).startswith("right eye: only 8 views")
    # The board given 10x too small: the eyes' intrinsics do not change, the baseline does.
    small = [Detection(d.index, d.ids, d.object_points / 10, d.image_points, d.markers) for d in left + right]
    assert "baseline between the eyes is 6.3 mm, outside 10 mm .. 1000 mm: check --square/" in _stereo_refusal(
        small[:40], small[40:])
    message = _stereo_refusal(left, right, max_rotation_deg=0.5)
    assert "eyes are rotated 0.9 deg from each other, above 0.5 deg" in message
    assert "stereo RMS reprojection error 0.2" in _stereo_refusal(left, right, max_rms_px=0.1)


def test_halves_that_do_not_match_fail_the_rectification_check(stereo_frames) -> None:
    # Every other frame's right half 2 px lower: no one rotation between the eyes explains both, the
    # stereo RMS stays under its 1 px gate (the error is shared by both eyes), the rows do not match.
    shifted = [np.hstack([f[:, :W], np.roll(f[:, W:], 2 * (i % 2), axis=0)]) for i, f in enumerate(stereo_frames)]
    found = re.match(r"after rectification matched corners are (\d\.\d\d) px apart vertically \(RMS\), above 0.5 px: ",
                     _stereo_refusal(*_detect_pairs(shifted)))
    assert found and 0.7 < float(found[1]) < 1.5


def test_swapped_halves_are_refused(stereo_frames) -> None:
    swapped = [np.hstack([f[:, W:], f[:, :W]]) for f in stereo_frames]
    assert re.match(r"the right half's eye sits 6[23]\.\d mm left of the left half's eye: the halves are swapped",
                    _stereo_refusal(*_detect_pairs(swapped)))


@pytest.fixture(scope="module")
def stereo_jpegs(stereo_frames, tmp_path_factory):
    folder = tmp_path_factory.mktemp("stereo") / "frames"
    folder.mkdir()
    for i, f in enumerate(stereo_frames):
        cv2.imwrite(str(folder / f"{i:04d}.jpg"), f, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return folder


def _stereo_rig(tmp_path, extra: str = "    stereo:\n      layout: side_by_side\n", name: str = "rig.yaml"):
    """sim-single with its tracking camera (the last device) as a 2560x720 side-by-side stereo camera."""
    path = _rig(tmp_path)
    text = path.read_text().replace("resolution: [1280, 720]", "resolution: [2560, 720]")
    path.with_name(name).write_text(text + extra)
    return path.with_name(name)


def _calibrate_stereo_cli(tmp_path, rig, source, out, *more: str):
    r = dexwild("calibrate", "--config", str(rig), "--camera", "tracking", "--input", str(source), "--out", str(out),
                *BOARD_ARGS, *more)
    assert r.returncode == 0 and "stereo: left fx" in r.stdout and "vertical error" in r.stdout, r.stderr
    return yaml.safe_load(out.read_text())


def test_command_calibrates_a_stereo_camera_and_its_blocks_paste_into_the_rig(stereo_jpegs, tmp_path) -> None:
    out = tmp_path / "tracking.yaml"
    block = _calibrate_stereo_cli(tmp_path, _stereo_rig(tmp_path), stereo_jpegs, out)
    text = out.read_text()
    assert all(f in text for f in ("# left eye: RMS", "# right eye: RMS", "# stereo: baseline 6", "2 eyes of 1280x720"))
    assert block["intrinsics"]["fx"] == pytest.approx(700, rel=0.005)
    assert set(block["stereo"]) == {"layout", "right_intrinsics", "rotation", "translation"}
    assert block["stereo"]["right_intrinsics"]["fx"] == pytest.approx(704, rel=0.005)
    assert np.linalg.norm(block["stereo"]["translation"]) == pytest.approx(np.linalg.norm(T_LR), rel=0.005)
    assert _angle_deg(cv2.Rodrigues(np.array(block["stereo"]["rotation"]))[0], R_LR) < 0.2

    # Pasted under the device, which then has no stereo: block of its own: the rig loads with them.
    rig = _stereo_rig(tmp_path, "".join("    " + line + "\n" for line in text.splitlines()), "pasted.yaml")
    cam = next(d for d in load_rig_config(rig).devices if d.name == "tracking")
    assert cam.intrinsics.fx == pytest.approx(block["intrinsics"]["fx"], abs=1e-3)
    assert cam.stereo.right_intrinsics.cy == pytest.approx(block["stereo"]["right_intrinsics"]["cy"], abs=1e-3)
    assert cam.stereo.right_intrinsics.distortion == pytest.approx(block["stereo"]["right_intrinsics"]["distortion"])
    assert cam.stereo.rotation == pytest.approx(block["stereo"]["rotation"], abs=1e-8)
    assert cam.stereo.translation == pytest.approx(block["stereo"]["translation"], abs=1e-7)
    # ... and the camera's calibration messages (what the device publishes) carry that pair.
    R, t = extrinsics(*stereo_pair(cam))
    assert _angle_deg(R, R_LR) < 0.2 and np.linalg.norm(t) == pytest.approx(np.linalg.norm(T_LR), rel=0.005)

    # One eye's frames for a stereo camera: refused in one line saying what a frame must be.
    single = tmp_path / "left"
    single.mkdir()
    for p in sorted(stereo_jpegs.iterdir())[:3]:
        cv2.imwrite(str(single / p.name), cv2.imread(str(p))[:, :W])
    r = dexwild("calibrate", "--config", str(_stereo_rig(tmp_path)), "--camera", "tracking", "--input", str(single),
                "--out", str(tmp_path / "no.yaml"), *BOARD_ARGS)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and not (tmp_path / "no.yaml").exists()
    assert "frame 0 is 1280x720 but tracking records at 2560x720 (both eyes side by side, 2 x 1280x720)" in r.stderr


def test_a_stereo_sequence_recorded_with_dexwild_record_calibrates(stereo_jpegs, tmp_path) -> None:
    # The docs' procedure: record the board with `dexwild record` (the real camera, here replaying
    # the frames, needs some calibration to open: placeholders), then calibrate from the episode.
    placeholder = "{fx: 900.0, fy: 900.0, cx: 640.0, cy: 360.0}"
    rig = _stereo_rig(tmp_path, "").read_text().replace("    simulated: true\n    resolution: [2560", (
        f"    simulated: false\n    port: {stereo_jpegs}/%04d.jpg\n    intrinsics: {placeholder}\n"
        f"    stereo:\n      right_intrinsics: {placeholder}\n    resolution: [2560"))
    (tmp_path / "record.yaml").write_text(rig)
    r = dexwild("record", "--config", str(tmp_path / "record.yaml"), "--data-root", str(tmp_path / "data"),
                "--episodes", "1", "--duration", "2", "--no-stdin")
    assert r.returncode == 0, r.stderr
    (episode,) = (tmp_path / "data").glob("*/*.mcap")  # /tracking/image: the 40 frames, looped, as delivered
    block = _calibrate_stereo_cli(tmp_path, tmp_path / "record.yaml", episode, tmp_path / "t.yaml", "--every", "1")
    assert block["intrinsics"]["fx"] == pytest.approx(700, rel=0.005)
    assert np.linalg.norm(block["stereo"]["translation"]) == pytest.approx(np.linalg.norm(T_LR), rel=0.005)
