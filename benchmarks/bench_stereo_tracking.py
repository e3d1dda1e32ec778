"""Stereo vs. mono wrist tracking error at 0.5, 1.0 and 1.5 m on a ZED Mini-like pair.

Run: python benchmarks/bench_stereo_tracking.py [--n 100] [--distances 0.5 1.0 1.5] [--seed 0]
                                              [--fx 700] [--baseline 0.063] [--blur PX] [--noise SIGMA]
                                              [--quality Q]

The pair: per eye 1280x720, fx = fy = 700 px (a ZED Mini's HD intrinsics are about that), principal
point at the image centre, no distortion, 63 mm baseline with a small rotation between the eyes
(0.2 deg, as a factory calibration has); its calibration messages come from
contract.stereo.stereo_calibrations and the tracker reads them back as an episode would. Frames:
devices.sim TrackingRenderer per eye (the left eye at the cube pose, the right eye at the pose moved
by the extrinsics; each eye its own background and sensor noise) with the simulated camera's
defaults (TrackingCameraConfig: optical blur 0.7 px, sensor noise sigma 2 grey levels, JPEG q90),
left|right side by side in one JPEG. Mono: the left half alone (its own JPEG of the same image)
through the mono path, on the same poses.

Per distance, N cube orientations from the simulated scene (SimWorld: 1-3 faces visible), each cube
moved along its line of sight to that depth, still. Each pose is tracked as in an episode: a fresh
tracker acquires the cube in one frame (full-resolution whole-frame search, acquire_scale 1.0, so a
1.5 m cube's 30 px markers are found at fx 700), then the next frame (new sensor noise) is tracked
from that prediction and is the one measured and timed (one core, CPU time of this process in
WristTracker.track, JPEG decode included; the grey decode alone is printed beside it). Errors are
of the wrist (cube pose x 10 cm offset) against the rendered truth, over the poses both methods
tracked; every figure states its sample count.
"""
from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from contract.stereo import stereo_calibrations
from contract.wrist_cube import WRIST_OFFSET_M, wrist_cube
from devices.config import SimulationConfig, TrackingCameraConfig
from devices.sim import CubeView, SimWorld, TrackingRenderer, encode_jpeg
from trainer.process.tracking import Observation, StereoCameraModel, TrackingConfig, WristTracker

W, H = 1280, 720
SIDE = "right"
ROTATION_RL = np.array([0.002, -0.003, 0.001])  # Rodrigues, radians (~0.2 deg): a real pair is never exactly parallel


def stereo_pair(fx: float, baseline_m: float) -> StereoCameraModel:
    K = np.array([[fx, 0.0, (W - 1) / 2.0], [0.0, fx, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
    R = cv2.Rodrigues(ROTATION_RL)[0]
    left, right = stereo_calibrations((W, H), K, np.zeros(5), K, np.zeros(5), R, np.array([-baseline_m, 0.0, 0.0]))
    return StereoCameraModel.from_calibrations(left, right)


def errors(obs: Observation | None, R: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    """(wrist position error mm, rotation error deg) against the cube pose (R, p); NaN: no pose."""
    if obs is None:
        return float("nan"), float("nan")
    trans = np.linalg.norm(obs.p - (p + R @ np.asarray(WRIST_OFFSET_M))) * 1000
    return float(trans), float(np.degrees(Rotation.from_matrix(obs.R.T @ R).magnitude()))


def run_distance(depth: float, camera: StereoCameraModel, args: argparse.Namespace) -> dict[str, np.ndarray]:
    cam_cfg = TrackingCameraConfig(name="tracking")
    blur = cam_cfg.optical_blur_px if args.blur is None else args.blur
    noise = cam_cfg.noise_sigma if args.noise is None else args.noise
    quality = cam_cfg.jpeg_quality if args.quality is None else args.quality
    eyes = [TrackingRenderer(W, H, c.K, seed=args.seed + k, blur_px=blur, noise_sigma=noise)
            for k, c in enumerate((camera.left, camera.right))]
    world = SimWorld(SimulationConfig(seed=args.seed, occlusion_share=0.0, out_of_view_share=0.0), [SIDE])
    rng = np.random.default_rng([args.seed, int(depth * 1000)])
    config = TrackingConfig(acquire_scale=1.0)
    cube = wrist_cube(SIDE)
    rows: dict[str, list[float]] = {k: [] for k in ("s_pos", "s_rot", "m_pos", "m_rot", "s_ms", "m_ms", "s_dec",
                                                     "m_dec", "views", "seen_l", "seen_r")}
    for k, t in enumerate(rng.uniform(0.0, 3000.0, args.n)):
        R, p = world.cube_in_camera(SIDE, t)
        p = p / p[2] * depth
        poses = ((R, p), camera.to_right(R, p))
        frames = []
        for key in (2 * k, 2 * k + 1):  # the acquiring frame, then the measured one
            imgs, seen = zip(*(eye.render([CubeView(cube, *pose)], noise_key=key) for eye, pose in zip(eyes, poses)))
            frames.append((encode_jpeg(np.hstack(imgs), quality), encode_jpeg(imgs[0], quality)))
        rows["seen_l"].append(seen[0][0].visible)
        rows["seen_r"].append(seen[1][0].visible)
        for name, cam, which in (("s", camera, 0), ("m", camera.left, 1)):
            tracker = WristTracker(cam, [SIDE], config)
            tracker.track(frames[0][which])
            t0 = time.process_time()
            obs = tracker.track(frames[1][which])[SIDE]
            t1 = time.process_time()
            cv2.imdecode(np.frombuffer(frames[1][which], np.uint8), cv2.IMREAD_GRAYSCALE)
            rows[f"{name}_ms"].append((t1 - t0) * 1e3)
            rows[f"{name}_dec"].append((time.process_time() - t1) * 1e3)
            e_pos, e_rot = errors(obs, R, p)
            rows[f"{name}_pos"].append(e_pos)
            rows[f"{name}_rot"].append(e_rot)
            if name == "s":
                rows["views"].append(obs.n_views if obs is not None else 0)
    return {k: np.array(v, float) for k, v in rows.items()}


def med_p95(x: np.ndarray) -> str:
    return f"{np.median(x):5.2f} / {np.percentile(x, 95):5.2f}" if len(x) else "    - /     -"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100, help="cube poses per distance (at least 60)")
    ap.add_argument("--distances", type=float, nargs="+", default=[0.5, 1.0, 1.5])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fx", type=float, default=700.0)
    ap.add_argument("--baseline", type=float, default=0.063, help="metres")
    ap.add_argument("--blur", type=float, help="optical blur sigma, px (camera default 0.7)")
    ap.add_argument("--noise", type=float, help="sensor noise sigma, grey levels (camera default 2)")
    ap.add_argument("--quality", type=int, help="JPEG quality (camera default 90)")
    args = ap.parse_args()
    if args.n < 60:
        ap.error("--n must be at least 60: fewer poses give no meaningful 95th percentile")
    cv2.setNumThreads(1)
    camera = stereo_pair(args.fx, args.baseline)
    print(f"stereo vs mono wrist tracking, {W}x{H} per eye, fx {args.fx:g} px, baseline "
          f"{camera.baseline_m * 1e3:.0f} mm, {args.n} poses per distance, one core")
    print("  depth  method   tracked  both-eye   poses   wrist pos mm med / p95   rot deg med / p95"
          "   ms/frame (decode)")
    for depth in args.distances:
        r = run_distance(depth, camera, args)
        both = ~np.isnan(r["s_pos"]) & ~np.isnan(r["m_pos"])
        for name, label in (("s", "stereo"), ("m", "mono")):
            tracked = int((~np.isnan(r[f"{name}_pos"])).sum())
            two = f"{int((r['views'] == 2).sum()):4d}" if name == "s" else "   -"
            print(f"  {depth:4.1f} m  {label:6s}  {tracked:4d}/{args.n:<4d}   {two}     {int(both.sum()):4d}"
                  f"       {med_p95(r[f'{name}_pos'][both]):>13s}       {med_p95(r[f'{name}_rot'][both]):>13s}"
                  f"      {np.median(r[f'{name}_ms']):5.2f} ({np.median(r[f'{name}_dec']):4.2f})")
        print(f"          cube visible in the left eye {int(r['seen_l'].sum())}, right eye {int(r['seen_r'].sum())} "
              f"of {args.n}")


if __name__ == "__main__":
    main()
