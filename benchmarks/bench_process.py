"""Processing benchmark: per-stage frames/s and whole-episode speed as a multiple of real time,
on one core and on all cores (Ray), on simulated single-hand episodes (jittered stamps, as the
simulation's default); beside speed, the final dataset's error against the simulation's truth
(trainer/process/fidelity.py: the zarr store's `ee_pose` and the fingertips of its `hand_joints`),
on the episodes as recorded and again with tracking outliers injected into the tracker's result
(position jumps of 5-20 cm in 1% of the tracked frames, and as many frames again in 3-frame bursts)
before the rest of the pipeline runs.

    .venv/bin/python benchmarks/bench_process.py [--episodes 4] [--seconds 10] [--depth 1.0 1.5]
        [--config configs/sim-stereo.yaml]   (a stereo tracking camera: pose over both views)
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
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")  # one core means one core

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from app.config import load_rig_config  # noqa: E402
from app.wiring import simulate_rig  # noqa: E402
from contract import topics as T  # noqa: E402
from contract.reader import EpisodeReader  # noqa: E402
from trainer.process import episode as ep_mod  # noqa: E402
from trainer.process.config import ProcessConfig  # noqa: E402
from trainer.process.dataset import write_dataset  # noqa: E402
from trainer.process.episode import process_episode  # noqa: E402
from trainer.process.retarget import retargeter as retargeter_for  # noqa: E402
from trainer.process.runner import process_store  # noqa: E402
from trainer.process.tracking import EpisodeTracker  # noqa: E402
from trainer.store import RawStore  # noqa: E402


FINGERS = ("thumb", "index", "middle", "ring", "pinky")


def inject_outliers(tracks: dict, rng: np.random.Generator, share: float = 0.01, burst: int = 3) -> int:
    """Jumps of 5-20 cm (random direction) in `share` of each track's valid frames, and bursts of
    `burst` consecutive frames sharing one jump, covering as many frames again; in place. The frames
    stay valid, as a tracker that failed to reject them leaves them. Returns the frames changed."""
    changed = 0
    for tr in tracks.values():
        idx = np.flatnonzero(tr.valid)
        n = int(round(share * len(tr.valid)))
        if len(idx) < 2 * n + burst or not n:
            continue
        singles = rng.choice(idx, n, replace=False)
        starts = rng.choice(idx[:-burst], max(1, n // burst), replace=False)
        for group in [[i] for i in singles] + [list(range(s, s + burst)) for s in starts]:
            d = rng.normal(size=3)
            jump = d / np.linalg.norm(d) * rng.uniform(0.05, 0.20)
            for i in group:
                if tr.valid[i]:
                    tr.p[i] = tr.p[i] + jump
                    changed += 1
    return changed


def _fmt(stats: dict | None, n: int, keys: tuple[str, ...] = ("median", "p95", "max")) -> str:
    if not stats or not n:
        return "-"
    return " / ".join("n<20" if stats.get(k) is None else f"{stats[k]:.2f}" for k in keys)


def truth_rows(pooled: dict, side: str = "right") -> list[tuple[str, int, str]]:
    """(figure, samples, "med / p95 / max") of a dataset's pooled truth figures."""
    rows = []
    for label, key, count in (("tracker", "tracking", "frames"), ("dataset ee_pose", "dataset", "steps"),
                              ("  tracked steps", "dataset_tracked", "steps"), ("  filled steps", "dataset_filled", "steps")):
        t = pooled.get(key, {}).get(side)
        if t:
            rows.append((f"{label} position mm", t[count], _fmt(t["trans_mm"], t[count])))
            rows.append((f"{label} rotation deg", t[count], _fmt(t["rot_deg"], t[count])))
            if "stamp_ms" in t:  # capture estimate - true capture of the tracked frames
                rows.append((f"{label} stamp ms", t[count], _fmt(t["stamp_ms"], t[count])))
    rt = pooled.get("retarget", {}).get(side)
    if rt:
        for label, key in (("tip fit", "fit_mm"), ("tip vs truth", "vs_truth_mm")):
            for f in FINGERS:
                if f in rt[key]:
                    rows.append((f"{label} {f} mm", rt["frames"], _fmt(rt[key][f], rt["frames"])))
    return rows


def print_truth(clean: dict, outliers: dict, injected: int) -> None:
    print(f"final dataset against simulated truth (med / p95 / max, n = frames or steps compared; "
          f"{clean.get('episodes', 0)} episodes):")
    a, b = truth_rows(clean), {r[0]: r[1:] for r in truth_rows(outliers)}
    print(f"  {'':<30} {'n':>6}  {'as recorded':<24} {'n':>6}  with {injected} outlier frames injected")
    for name, n, text in a:
        n2, text2 = b.get(name, (0, "-"))
        print(f"  {name:<30} {n:>6}  {text:<24} {n2:>6}  {text2}")


def simulate(tmp: Path, config: Path, episodes: int, seconds: float, depth: list[float] | None) -> RawStore:
    rig = load_rig_config(config, tmp / "rec")
    if depth:
        rig.simulation.cube_depth_m = (depth[0], depth[1])
    simulate_rig(rig, episodes, seconds)
    store = RawStore(tmp / "store")
    store.import_recorder_data(tmp / "rec")
    return store


def track_like_the_pipeline(path: Path, config: ProcessConfig) -> tuple[int, int, float]:
    """(frames in the file, frames tracked, seconds): the episode's tracking frames through the
    pipeline's tracker, which skips (without decoding) frames beyond the rate it needs."""
    with EpisodeReader(path, ground_truth=True) as r:
        n_frames = r.topic_counts()[T.TRACKING_IMAGE]
        t0 = time.perf_counter()
        rate = config.policy_hz * config.tracking.poses_per_step
        tracker = EpisodeTracker.for_reader(r, ["right"], config.tracking, rate or None)
        for m in r.messages([T.TRACKING_IMAGE]):
            if tracker.wants(m.publish_time_ns):
                tracker.add(m.publish_time_ns, m.payload.data)
        tracks = tracker.finish()
        return n_frames, len(tracks["right"].t_ns), time.perf_counter() - t0


def one_core(tmp: Path, episodes: list, seconds: float, config: ProcessConfig) -> None:
    path = episodes[0].path
    n_frames, n_tracked, t_track = track_like_the_pipeline(path, config)
    with EpisodeReader(path, ground_truth=True) as r:
        skel = np.stack([m.payload.positions for m in r.messages([T.glove_skeleton("right")])])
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
    try:
        t0 = time.perf_counter()
        out = process_episode(path, config)
        t_episode = time.perf_counter() - t0
    finally:
        ep_mod._align = original
    outs = [process_episode(e.path, config) for e in episodes]
    t0 = time.perf_counter()
    write_dataset(tmp / "bench.zarr", [o for o in outs if o.status == "kept"], config)
    t_write = time.perf_counter() - t0
    total_steps = sum(o.stats.get("steps", 0) for o in outs)
    print("one core:")
    print(f"  tracking (decode + detect + PnP):  {n_tracked / t_track:8.0f} frames/s ({n_tracked} of {n_frames} frames tracked)")
    print(f"  retargeting (LEAP V2):             {len(skel) / t_retarget:8.0f} frames/s")
    print(f"  alignment + palm images (224):     {out.stats['steps'] / align_time['s']:8.0f} steps/s")
    print(f"  dataset writing:                   {total_steps / t_write:8.0f} steps/s")
    print(f"  whole episode: {t_episode:.2f} s for {seconds:g} s = {seconds / t_episode:.1f}x real time")


def all_cores(tmp: Path, config: ProcessConfig, seconds_of_data: float):
    import ray

    cores = os.cpu_count() or 1
    shutil.rmtree(tmp / "store" / "work", ignore_errors=True)
    t0 = time.perf_counter()
    ray.init(num_cpus=cores, include_dashboard=False, log_to_driver=False)
    print(f"Ray start-up: {time.perf_counter() - t0:.1f} s (once per `dexwild process`)")
    try:
        t0 = time.perf_counter()
        summary = process_store(tmp / "store", config, workers=cores, progress=False)
        wall = time.perf_counter() - t0
    finally:
        ray.shutdown()
    print(f"all cores ({cores} Ray workers, including the datasets and the report):")
    print(f"  {summary.processed} episodes, {seconds_of_data:g} s of data in {wall:.1f} s = {seconds_of_data / wall:.1f}x real time")
    return summary


def with_outliers(tmp: Path, config: ProcessConfig, episodes: int):
    """The same episodes processed again, in this process (where the patch applies), with outliers
    injected into each tracking result before the cleanup downstream of tracking sees it."""
    rng, injected, calls = np.random.default_rng(8), [0], [0]
    tracker_class = ep_mod.EpisodeTracker
    finish = tracker_class.finish

    def finish_with_outliers(self, *a, **k):
        tracks = finish(self, *a, **k)
        calls[0] += 1
        injected[0] += inject_outliers(tracks, rng)
        return tracks

    tracker_class.finish = finish_with_outliers
    try:
        shutil.copytree(tmp / "store" / "raw", tmp / "outliers" / "raw")
        summary = process_store(tmp / "outliers", config, workers=0, progress=False)
    finally:
        tracker_class.finish = finish
    if calls[0] != episodes:
        sys.exit(f"outlier injection ran on {calls[0]} of {episodes} episodes: the pipeline no longer "
                 "tracks through trainer.process.episode.EpisodeTracker.finish; adapt the patch")
    return summary, injected[0]


def flagged(summary) -> int:
    """Frames the cleanup made invalid as outliers (stats of trainer.process.episode)."""
    return sum(sum(r["stats"].get("wrist_outliers", {}).values()) for r in summary.outcomes.values())


def human_truth(summary) -> dict:
    return next((d.truth for d in summary.datasets if d.path.name == "human-right.zarr"), {})


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--depth", type=float, nargs=2, metavar=("NEAR", "FAR"),
                    help="the wrist cube's distance band in metres (default: the simulation's)")
    ap.add_argument("--config", type=Path, default=REPO / "configs/sim-single.yaml",
                    help="a simulated single-hand (right) rig (default: configs/sim-single.yaml)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    config = ProcessConfig()
    with tempfile.TemporaryDirectory(prefix="dexwild-process-bench-") as tmp:
        tmp = Path(tmp)
        episodes = simulate(tmp, args.config, args.episodes, args.seconds, args.depth).episodes()
        rig = load_rig_config(args.config, tmp / "rec")
        depth = args.depth or rig.simulation.cube_depth_m
        cam = next(d for d in rig.devices if d.kind == "tracking_camera")
        kind = f"{cam.resolution[0]}x{cam.resolution[1]} {'stereo side-by-side' if cam.stereo else 'mono'}"
        print(f"{args.episodes} simulated episodes of {args.seconds:g} s ({args.config.stem}: {kind} tracking @ 60, "
              f"glove @ 120, 2 palm @ 60; cube {depth[0]:g}-{depth[1]:g} m away; stamps jittered up to "
              f"{rig.simulation.timestamp_jitter_ms:g} ms)")
        one_core(tmp, episodes, args.seconds, config)
        clean = all_cores(tmp, config, args.episodes * args.seconds)
        dirty, injected = with_outliers(tmp, config, args.episodes)
        print(f"{len(clean.kept)} / {len(dirty.kept)} of {args.episodes} episodes kept (as recorded / with outliers); "
              f"tracked frames the cleanup flagged as outliers: {flagged(clean)} / {flagged(dirty)} "
              "(the tracker rows count the frames left valid)")
        print_truth(human_truth(clean), human_truth(dirty), injected)


if __name__ == "__main__":
    main()
