"""Training-data benchmark: samples/s of loading alone (trainer/data, no model) with 0, 1 and 2 worker
processes, and where a sample's time goes (JPEG read and decode, augmentation, the action chunk),
on datasets processed from simulated episodes: 224 px palm images, 2 cameras, chunks of 48, the
co-training mix robot:human 1:2, augmentation on. Figures are for this machine; compare them with
the training step rate (docs/TRAINING.md: loading must be at least 3x the steps' samples/s).

    .venv/bin/python benchmarks/bench_train_data.py [--batches 20] [--batch-size 32] [--workers 0 1 2]
        [--dataset robot.zarr human.zarr]   (existing datasets instead of simulated ones)
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import cv2
import numpy as np

from trainer.data import DataConfig, DatasetSpec, ReplayBuffer, make_loader
from trainer.data.augment import decode_jpeg, sample_images
from trainer.data.samples import action_chunk, state_rows


def simulate(root: Path, episodes: int, seconds: float) -> list[Path]:
    from app.config import load_rig_config
    from app.wiring import simulate_rig
    from trainer.process.config import ProcessConfig
    from trainer.process.runner import process_store
    from trainer.store import RawStore

    for config, n in (("sim-robot.yaml", max(1, episodes // 2)), ("sim-single.yaml", episodes)):
        simulate_rig(load_rig_config(REPO / "configs" / config, root / "recorded"), n, seconds)
    RawStore(root / "store").import_recorder_data(root / "recorded")
    process_store(root / "store", ProcessConfig(), workers=0, progress=False)
    d = root / "store" / "datasets"
    return [d / "robot-right.zarr", d / "human-right.zarr"]


def loading_rate(config: DataConfig, batches: int) -> tuple[float, float]:
    """(samples/s over `batches` batches after the first, seconds to the first batch)."""
    loader = make_loader(config)
    t0 = time.perf_counter()
    it = iter(loader)
    next(it)  # starts the workers
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * config.batch_size / (time.perf_counter() - t0), first


def breakdown(config: DataConfig, samples: int) -> dict[str, float]:
    """Mean ms per sample of each stage, in this process (one core), over the same drawn samples."""
    loader = make_loader(config)
    ds = loader.dataset
    keys = [k for b in range(samples // config.batch_size + 1) for k in loader.sampler.batch(b)][:samples]
    cams = ds.cameras
    t: dict[str, float] = {"read": 0.0, "decode": 0.0, "images": 0.0, "chunk+state": 0.0, "whole sample": 0.0}
    for d, step, seed in keys:
        buf = ds.buffers[d]
        a = time.perf_counter()
        jpegs = [buf.image_array(c, step) for c in cams]
        b = time.perf_counter()
        for j in jpegs:
            decode_jpeg(j)
        c = time.perf_counter()
        sample_images(jpegs, cams, config.image_size, config.augmentation, seed)  # decode + augment
        e = time.perf_counter()
        action_chunk(buf.array("ee_pose"), buf.array("hand_joints"), buf.array("valid"), buf.episode_ends, step,
                     config.action_horizon, len(buf.sides))
        state_rows(buf.array("state"), np.array([step]), buf.episode_ends, config.proprio_horizon)
        f = time.perf_counter()
        ds.sample(d, step, seed)
        g = time.perf_counter()
        t["read"] += b - a
        t["decode"] += c - b
        t["images"] += e - c
        t["chunk+state"] += f - e
        t["whole sample"] += g - f
    return {k: v / len(keys) * 1e3 for k, v in t.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=4, help="simulated human episodes (robot: half)")
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--dataset", type=Path, nargs=2, metavar=("ROBOT", "HUMAN"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_train_data_") as tmp:
        if args.dataset:
            robot, human = args.dataset
        else:
            t0 = time.perf_counter()
            robot, human = simulate(Path(tmp), args.episodes, args.seconds)
            print(f"simulated and processed in {time.perf_counter() - t0:.0f} s")
        bufs = [ReplayBuffer(robot), ReplayBuffer(human)]
        jpeg = np.mean([len(b.image(b.cameras[0], b.n_steps // 2)) for b in bufs])
        print(f"datasets: robot {bufs[0].n_steps} steps, human {bufs[1].n_steps} steps; cameras {bufs[1].cameras}, "
              f"{bufs[1].image_size} px, JPEG ~{jpeg / 1024:.1f} KiB; CPU cores: {os.cpu_count()}, "
              f"OpenCV {cv2.__version__} threads {cv2.getNumThreads()}")

        def config(workers: int) -> DataConfig:
            return DataConfig(datasets=[DatasetSpec(robot, "robot", 1.0), DatasetSpec(human, "human", 2.0)],
                              batch_size=args.batch_size, action_horizon=48, image_size=224, num_workers=workers)

        cv2.setNumThreads(1)  # the per-stage figures are for one core, as one worker has
        stages = breakdown(config(0), 10 * args.batch_size)
        whole = stages["whole sample"]
        print("\nper sample, one core (ms): " + ", ".join(f"{k} {v:.2f}" for k, v in stages.items()))
        print(f"  JPEG decode share of a sample: {stages['decode'] / whole:.0%} "
              f"(read {stages['read'] / whole:.0%}, decode + crop + jitter {stages['images'] / whole:.0%}, "
              f"chunk + state {stages['chunk+state'] / whole:.0%}); one core ~{1e3 / whole:.0f} samples/s")
        cv2.setNumThreads(-1)
        print(f"\nloading alone, batch {args.batch_size}, {args.batches} batches after the first:")
        for w in args.workers:
            rate, first = loading_rate(config(w), args.batches)
            print(f"  {w} workers: {rate:7.0f} samples/s  ({rate / args.batch_size:5.1f} batches/s; "
                  f"first batch after {first:.1f} s)")


if __name__ == "__main__":  # the workers start by forkserver/spawn and must not rerun this
    main()
