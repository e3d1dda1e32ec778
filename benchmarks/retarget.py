"""Retargeting benchmark: frames/s on one core and fingertip error, LEAP Hand V2 and v1.

Three workloads per hand (right hand):
  * reachable, independent: targets = the robot's own FK (mid + tip frames) at uniformly random
    joint configurations within limits, solved as unordered frames (temporal=False);
  * reachable, trajectories: smooth random joint trajectories (120 Hz episodes), solved as
    episodes (warm start from the previous frame, smoothing);
  * human: simulated glove skeletons (devices.sim.hand_model, grasping, ~1 mm glove noise) as an
    episode; the error is after scaling and mapping (robot base frame), what the pipeline reports.
Single-threaded BLAS/OpenMP; the Retargeter's one-off pose table is built before timing.

    .venv/bin/python benchmarks/retarget.py [--frames 20000]
"""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from devices.sim.hand_model import hand_skeleton  # noqa: E402
from trainer.hands.kinematics import HandModel  # noqa: E402
from trainer.process.retarget import Retargeter, fingertip_error_summary  # noqa: E402


def targets_of(rt: Retargeter, q: np.ndarray) -> np.ndarray:
    fk = rt.hand.fk(q)
    return np.stack([np.stack([fk[f"{f}_{k}"] for k in ("mid", "tip")], 1) for f in rt.fingers], 1)


def timed(fn, repeats: int = 2):
    best, out = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return out, best


def row(name: str, frames: int, seconds: float, err_m: np.ndarray, res, hand: HandModel) -> str:
    err = err_m * 1e3
    ok = bool(np.all(res.q >= hand.lower) and np.all(res.q <= hand.upper))
    return (f"  {name:<26} {frames / seconds:>9.0f} {np.nanmedian(err):>10.3f} {np.nanpercentile(err, 95):>9.3f}"
            f" {np.nanmax(err):>9.2f}   {'yes' if ok else 'NO'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=20000, help="frames per workload")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    header = f"  {'workload':<26} {'frames/s':>9} {'median mm':>10} {'p95 mm':>9} {'max mm':>9}   limits"
    for name in ("leap_v2", "leap_v1"):
        hand = HandModel.load(name, "right")
        rt = Retargeter(hand)
        rt._table()  # built once per Retargeter; not part of the per-frame cost
        print(f"\n{name} (right), {hand.num_joints} joints, fingers {', '.join(rt.fingers)}")
        print(header)
        q = hand.random_q(args.frames, rng)
        tg = targets_of(rt, q)
        res, sec = timed(lambda: rt.solve(tg, temporal=False))
        print(row("reachable, independent", len(tg), sec, res.tip_error_m, res, hand))

        length = 600  # 5 s episodes at 120 Hz, a cosine blend between two random poses each
        t = (0.5 - 0.5 * np.cos(np.pi * np.linspace(0.0, 1.0, length)))[:, None]
        episodes = [targets_of(rt, a + (b - a) * t) for a, b in hand.random_q(2 * max(1, args.frames // length), rng)
                    .reshape(-1, 2, hand.num_joints)]
        results, sec = timed(lambda: [rt.solve(e) for e in episodes])
        err = np.concatenate([r.tip_error_m for r in results])
        print(row("reachable, trajectories", len(err), sec, err, results[-1], hand))

        grasp = 0.5 - 0.5 * np.cos(np.linspace(0.0, 2 * np.pi * 8, args.frames))  # 8 grasps
        skeleton = np.stack([hand_skeleton(g, "right")[0] for g in grasp])
        skeleton = skeleton + rng.normal(0.0, 0.001, skeleton.shape)
        res, sec = timed(lambda: rt.retarget(skeleton))
        print(row("human (sim glove)", len(skeleton), sec, res.tip_error_m, res, hand))
        summary = fingertip_error_summary(res)
        print("    human per finger (median / p95 mm): " + ", ".join(
            f"{f} {v['median_mm']:.1f} / {v['p95_mm']:.1f}" for f, v in summary["per_finger"].items()))
    print("\nFor comparison (issue 4, LEAP V2, reachable targets): the paper's PyBullet IK ~1300 frames/s"
          " at ~10 mm median; dex-retargeting ~1000 frames/s at ~6 mm.")


if __name__ == "__main__":
    main()
