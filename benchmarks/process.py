"""Processing benchmark: per-stage frames/s and whole-episode speed as a multiple of real time,
on one core and on all cores (Ray), on simulated single-hand episodes.

    .venv/bin/python benchmarks/process.py [--episodes 4] [--seconds 10]
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")  # one core means one core

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from app.config import load_rig_config  # noqa: E402
from app.wiring import build_devices, recorder_settings  # noqa: E402
from recorder.format.reader import EpisodeReader  # noqa: E402
from recorder.simulate import simulate_episodes  # noqa: E402
from trainer.process import episode as ep_mod  # noqa: E402
from trainer.process.config import ProcessConfig  # noqa: E402
from trainer.process.dataset import write_dataset  # noqa: E402
from trainer.process.episode import process_episode  # noqa: E402
from trainer.process.retarget import retargeter as retargeter_for  # noqa: E402
from trainer.process.runner import process_store  # noqa: E402
from trainer.process.tracking import track_reader  # noqa: E402
from trainer.store import RawStore  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    config = ProcessConfig()
    with tempfile.TemporaryDirectory(prefix="dexwild-process-bench-") as tmp:
        tmp = Path(tmp)
        rig = load_rig_config(REPO / "configs/sim-single.yaml", tmp / "rec")
        simulate_episodes(recorder_settings(rig), build_devices(rig), args.episodes, args.seconds)
        store = RawStore(tmp / "store")
        store.import_recorder_data(tmp / "rec")
        episodes = store.episodes()
        path = episodes[0].path

        with EpisodeReader(path) as r:
            n_frames = r.topic_counts()["/tracking/image"]
            t0 = time.perf_counter()
            track_reader(r, ["right"], config.tracking)
            t_track = time.perf_counter() - t0
            skel = np.stack([m.payload.positions for m in r.messages(["/right/glove/skeleton"])])
        retargeter = retargeter_for(config.hand, "right", config.retarget)
        retargeter.retarget(skel[:10])  # its pose table is built once per process, not per episode
        t0 = time.perf_counter()
        retargeter.retarget(skel)
        t_retarget = time.perf_counter() - t0

        align_time = {}
        original = ep_mod._align

        def timed_align(*a, **k):
            t = time.perf_counter()
            res = original(*a, **k)
            align_time["s"] = time.perf_counter() - t
            return res

        ep_mod._align = timed_align
        t0 = time.perf_counter()
        out = process_episode(path, config)
        t_episode = time.perf_counter() - t0
        ep_mod._align = original
        steps = out.stats["steps"]
        outs = [process_episode(e.path, config) for e in episodes]
        t0 = time.perf_counter()
        write_dataset(tmp / "bench.zarr", [o for o in outs if o.status == "kept"], config)
        t_write = time.perf_counter() - t0
        total_steps = sum(o.stats.get("steps", 0) for o in outs)

        print(f"{args.episodes} simulated episodes of {args.seconds:g} s (sim-single: 1280x720 tracking @ 60, glove @ 120, 2 palm @ 60)")
        print("one core:")
        print(f"  tracking (decode + detect + PnP): {n_frames / t_track:8.0f} frames/s")
        print(f"  retargeting (LEAP V2):            {len(skel) / t_retarget:8.0f} frames/s")
        print(f"  alignment + palm images (224):    {steps / align_time['s']:8.0f} steps/s")
        print(f"  dataset writing:                  {total_steps / t_write:8.0f} steps/s")
        print(f"  whole episode: {t_episode:.2f} s for {args.seconds:g} s = {args.seconds / t_episode:.1f}x real time")
        cores = os.cpu_count() or 1
        shutil.rmtree(tmp / "store" / "work", ignore_errors=True)
        import ray

        t0 = time.perf_counter()
        ray.init(num_cpus=cores, include_dashboard=False, log_to_driver=False)
        print(f"Ray start-up: {time.perf_counter() - t0:.1f} s (once per `dexwild process`)")
        t0 = time.perf_counter()
        summary = process_store(tmp / "store", config, workers=cores, progress=False)
        wall = time.perf_counter() - t0
        print(f"all cores ({cores} Ray workers, including the datasets and the report):")
        print(f"  {summary.processed} episodes, {args.episodes * args.seconds:g} s of data in {wall:.1f} s = "
              f"{args.episodes * args.seconds / wall:.1f}x real time")


if __name__ == "__main__":
    main()
