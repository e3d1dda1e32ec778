"""Wrist tracking: frames/s per core at 1280x720 (with and without JPEG decode) and accuracy against
the simulation's ground truth, by depth band.

Run: python benchmarks/tracking.py [--rig sim-single sim-bimanual] [--seconds 10] [--seed 0]
                                   [--occlusion 0.3] [--episode PATH] [--rendered 300] [--repeat 3]
Simulates one episode per rig (or reads --episode), then tracks its /tracking/image frames on one
core (cv2.setNumThreads(1)). Depth bands are the true wrist depth (the cube's trajectory spans
0.4-1.3 m; the wrist sits 10 cm behind the cube); --rendered N adds N frames rendered directly at
cube depths of 0.4-1.5 m (a fresh tracker per frame: the whole-frame search path).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # before benchmarks/ itself, whose recorder.py would shadow the package

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from app.config import load_rig_config  # noqa: E402
from app.wiring import build_devices, recorder_settings  # noqa: E402
from devices import topics  # noqa: E402
from devices.config import SimulationConfig  # noqa: E402
from devices.sim import CubeView, SimWorld, TrackingRenderer, default_camera_matrix, encode_jpeg  # noqa: E402
from devices.wrist_cube import WRIST_OFFSET_M, wrist_cube  # noqa: E402
from recorder.format.reader import EpisodeReader  # noqa: E402
from recorder.simulate import simulate_episodes  # noqa: E402
from trainer.process.tracking import (  # noqa: E402
    CameraModel,
    TrackingConfig,
    WristTracker,
    track_episode,
    tracking_frames,
)

CONFIGS = REPO / "configs"
BANDS = ((0.4, 0.7), (0.7, 1.0), (1.0, 1.3), (1.3, 1.6))


def simulate(rig_name: str, seconds: float, seed: int, occlusion: float | None, root: Path) -> Path:
    rig = load_rig_config(CONFIGS / f"{rig_name}.yaml", root / rig_name)
    rig.simulation.seed = seed
    if occlusion is not None:
        rig.simulation.occlusion_share = occlusion
    simulate_episodes(recorder_settings(rig), build_devices(rig), episodes=1, duration_s=seconds)
    return sorted((root / rig_name).glob("*/*.mcap"))[0]


def best_of(repeat: int, fn) -> float:
    """Fastest of `repeat` runs, seconds (the least disturbed by the rest of the machine)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def speed(frames: list[tuple[int, bytes]], camera: CameraModel, sides: list[str], repeat: int) -> None:
    jpegs = [j for _, j in frames]
    n = len(jpegs)
    decode = lambda: [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_GRAYSCALE) for j in jpegs]  # noqa: E731
    grays = decode()
    t_gray = best_of(repeat, decode) / n
    t_colour = best_of(repeat, lambda: [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in jpegs]) / n
    t_track = best_of(repeat, lambda: [tr.track_gray(g) for tr in [WristTracker(camera, sides)] for g in grays]) / n
    t_full = best_of(repeat, lambda: [tr.track(j) for tr in [WristTracker(camera, sides)] for j in jpegs]) / n
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(wrist_cube(sides[0]).dictionary))
    t_opencv = best_of(1, lambda: [detector.detectMarkers(g) for g in grays[:120]]) / min(n, 120)
    w, h = camera.delivered_size
    print(f"  speed, one core, {w}x{h}, {n} frames (best of {repeat}):")
    print(f"    JPEG decode            {t_gray * 1e3:6.2f} ms  (grayscale; colour {t_colour * 1e3:.2f} ms)")
    print(f"    tracking, no decode    {t_track * 1e3:6.2f} ms  = {1 / t_track:6.0f} frames/s")
    print(f"    tracking with decode   {t_full * 1e3:6.2f} ms  = {1 / t_full:6.0f} frames/s")
    print(f"    (OpenCV ArucoDetector, defaults, whole frame: {t_opencv * 1e3:.2f} ms = {1 / t_opencv:.0f} frames/s)")


def report(label: str, depth: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> None:
    print(f"  accuracy ({label}):   frames   rot med / p95 (deg)   trans med / p95 (mm)")
    for lo, hi in BANDS + ((0.0, 9.9),):
        m = (depth >= lo) & (depth < hi)
        if not m.any():
            continue
        name = "all" if hi > 9 else f"{lo:.1f}-{hi:.1f} m"
        print(f"    {name:>10s}        {m.sum():6d}   {np.median(rot[m]):7.3f} / {np.percentile(rot[m], 95):6.3f}"
              f"       {np.median(trans[m]):7.3f} / {np.percentile(trans[m], 95):6.3f}")


def episode_accuracy(
    reader: EpisodeReader, frames: list[tuple[int, bytes]], camera: CameraModel, sides: list[str]
) -> None:
    t0 = time.perf_counter()
    tracks = track_episode(frames, camera, sides, TrackingConfig())
    elapsed = time.perf_counter() - t0
    print(f"  track_episode: {elapsed / len(frames) * 1e3:.2f} ms/frame incl. decode and jump rejection")
    for side in sides:
        tr = tracks[side]
        truth = {m.publish_time_ns: m.payload for m in reader.messages([topics.sim_wrist_pose(side)])}
        seen = {m.publish_time_ns: m.payload.data for m in reader.messages([topics.sim_cube_visibility(side)])}
        visible = np.array([seen[t]["visible"] for t in tr.t_ns])
        idx = np.flatnonzero(tr.valid)
        gt_p = np.array([truth[tr.t_ns[i]].position for i in idx])
        gt_q = np.array([truth[tr.t_ns[i]].orientation for i in idx])
        trans = np.linalg.norm(tr.p[idx] - gt_p, axis=1) * 1000
        rot = np.degrees((Rotation.from_quat(tr.quat[idx]).inv() * Rotation.from_quat(gt_q)).magnitude())
        print(f"  {side}: tracked {tr.tracked_share:.1%} of frames, cube visible in {visible.mean():.1%}; "
              f"pose where hidden: {int((tr.valid & ~visible).sum())}; invalid: {tr.reasons}")
        report(f"{side}, episode", gt_p[:, 2], rot, trans)


def rendered_accuracy(n: int, seed: int) -> None:
    """Frames rendered at depths drawn from 0.4-1.5 m (beyond the episode's 1.3 m)."""
    w, h = 1280, 720
    K = default_camera_matrix(w, h)
    renderer = TrackingRenderer(w, h, K, seed=seed)
    camera = CameraModel(K, np.zeros(5), w, h, 0)
    sides = ["left", "right"]
    world = SimWorld(SimulationConfig(seed=seed, occlusion_share=0.0, out_of_view_share=0.0), sides)
    rng = np.random.default_rng(seed)
    offset = np.asarray(WRIST_OFFSET_M)
    depth, rot, trans, missed = [], [], [], 0
    for k, t in enumerate(rng.uniform(0.0, 3000.0, n)):
        scene = {}
        for s in sides:
            R, p = world.cube_in_camera(s, t)
            scene[s] = (R, p / p[2] * rng.uniform(0.4, 1.5))
        image, seen = renderer.render([CubeView(wrist_cube(s), *scene[s]) for s in sides], noise_key=k)
        obs = WristTracker(camera, sides).track(encode_jpeg(image, 90))
        for s, sn in zip(sides, seen):
            R, p = scene[s]
            if obs[s] is None:
                missed += sn.visible
                continue
            depth.append(p[2])
            rot.append(np.degrees(Rotation.from_matrix(obs[s].R.T @ R).magnitude()))
            trans.append(np.linalg.norm(obs[s].p - (p + R @ offset)) * 1000)
    print(f"\nrendered frames, two cubes, 0.4-1.5 m, {n} frames: {missed} visible cubes not found")
    report("rendered, fresh tracker per frame", np.array(depth), np.array(rot), np.array(trans))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", nargs="+", default=["sim-single", "sim-bimanual"])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--occlusion", type=float, help="share of time a cube is occluded (rig default: 0.08)")
    ap.add_argument("--episode", type=Path, help="track this episode instead of simulating")
    ap.add_argument("--rendered", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        paths = [args.episode] if args.episode else [simulate(r, args.seconds, args.seed, args.occlusion, Path(tmp))
                                                   for r in args.rig]
        for path in paths:
            with EpisodeReader(path) as reader:
                sides = list(reader.meta.sides)
                camera = CameraModel.from_reader(reader)
                frames = list(tracking_frames(reader))
                print(f"\n{path.name}: {len(frames)} tracking frames, sides {sides}, rotation {camera.rotation}")
                speed(frames, camera, sides, args.repeat)
                if any(topics.sim_wrist_pose(s) in reader.topic_counts() for s in sides):
                    episode_accuracy(reader, frames, camera, sides)
    if args.rendered:
        rendered_accuracy(args.rendered, args.seed)


if __name__ == "__main__":
    main()
