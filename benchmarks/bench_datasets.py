"""Dataset build benchmark: the step that turns the per-episode cache into the training datasets
(`trainer.process.runner.build_datasets`, run by every `dexwild process` and every batch of
`dexwild process --watch`), on a store of cached kept episodes.

Prints the build's wall time, its rate in episodes and image megabytes per second, and its peak
memory (the child process's maximum resident set) beside the size of all the episodes' palm images:
a build that held every image at once would need at least that much. Three builds: the first; the
same episodes again (nothing changed: the current build is kept after comparing its per-step
arrays); one episode more (a new build, every frame copied again).

The episodes are synthetic cache entries written with the runner's own cache writer: one hand, two
palm cameras at the policy rate, each frame `--frame-kb` of random bytes (incompressible, as JPEG
data is), smooth wrist and joint trajectories. Processing itself is not timed here
(benchmarks/bench_process.py does that).

    .venv/bin/python benchmarks/bench_datasets.py [--episodes 60] [--seconds 30] [--frame-kb 20] [--dir /tmp]
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from contract.hands import joint_names  # noqa: E402
from trainer.process.config import ProcessConfig  # noqa: E402
from trainer.process.episode import KEPT, EpisodeOutcome  # noqa: E402
from trainer.process.images import pack  # noqa: E402
from trainer.process.runner import _save, build_datasets  # noqa: E402

CAMERAS = ["right_palm_thumb", "right_palm_pinky"]


def synthetic_episode(episode_id: str, steps: int, frame_bytes: int, config: ProcessConfig, seed: int) -> EpisodeOutcome:
    """A kept episode as the cache holds it: smooth wrist motion, joints, two cameras of frames."""
    rng = np.random.default_rng(seed)
    t_ns = 1_780_000_000_000_000_000 + np.arange(steps, dtype=np.int64) * int(1e9 / config.policy_hz)
    walk = np.cumsum(rng.normal(0, 0.002, (steps, 3)), axis=0) + [0.4, 0.0, 0.3]
    rotvec = np.cumsum(rng.normal(0, 0.01, (steps, 3)), axis=0)
    n_joints = len(joint_names(config.hand))
    joints = np.clip(np.cumsum(rng.normal(0, 0.01, (steps, n_joints)), axis=0), -1.0, 1.5)
    out = EpisodeOutcome(episode_id, KEPT, [], {"embodiment": "human", "sides": ["right"], "cameras": CAMERAS,
                                                "steps": steps, "invalid_steps": 0, "task": "bench"})
    out.arrays = {"t_ns": t_ns, "valid": np.ones(steps, bool), "p": walk[:, None, :],
                  "quat": Rotation.from_rotvec(rotvec).as_quat()[:, None, :], "joints": joints[:, None, :]}
    out.images = {c: pack([rng.bytes(frame_bytes) for _ in range(steps)]) for c in CAMERAS}
    return out


def build(work: Path, out_dir: Path, records_file: Path) -> None:
    """In a fresh child process, so that its peak resident memory is the build's alone."""
    records = json.loads(records_file.read_text())
    t0 = time.perf_counter()
    datasets = build_datasets(out_dir, work, records, ProcessConfig())
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(json.dumps({"wall_s": wall, "peak_bytes": peak, "datasets": [d.path.name for d in datasets],
                      "steps": sum(d.steps for d in datasets)}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=60)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--frame-kb", type=float, default=20.0)
    p.add_argument("--dir", default=tempfile.gettempdir())
    p.add_argument("--build", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.build:
        build(*(Path(a) for a in args.build))
        return
    config = ProcessConfig()
    root = Path(tempfile.mkdtemp(prefix="bench-datasets-", dir=args.dir))
    try:
        work, out_dir = root / "work", root / "datasets"
        work.mkdir()
        steps, frame = int(args.seconds * config.policy_hz), int(args.frame_kb * 1000)
        t0 = time.perf_counter()
        records = {}
        for i in range(args.episodes):
            eid = f"bench-20260101T000000Z-{i:04d}"
            records[eid] = _save(work, f"{i:064x}", synthetic_episode(eid, steps, frame, config, i), {})
        image_bytes = args.episodes * steps * frame * len(CAMERAS)
        print(f"{args.episodes} cached episodes of {args.seconds:g} s ({steps} steps, {len(CAMERAS)} cameras, "
              f"{args.frame_kb:g} KB frames): {image_bytes / 1e9:.2f} GB of images; made in {time.perf_counter() - t0:.1f} s")
        extra = f"bench-20260101T000000Z-{args.episodes:04d}"
        more = records | {extra: _save(work, f"{args.episodes:064x}", synthetic_episode(extra, steps, frame, config, args.episodes), {})}
        for label, recs, n in (("first build", records, args.episodes),
                               ("the same episodes again (the build is kept)", records, args.episodes),
                               ("one episode more (a new build)", more, args.episodes + 1)):
            (root / "records.json").write_text(json.dumps(recs, default=float))
            os.sync()  # the cache just written is not written back on the build's time
            done = subprocess.run([sys.executable, __file__, "--build", str(work), str(out_dir), str(root / "records.json")],
                                  check=True, capture_output=True, text=True)
            r = json.loads(done.stdout.strip().splitlines()[-1])
            images = image_bytes * n / args.episodes
            print(f"{label}: {r['wall_s']:.1f} s ({n / r['wall_s']:.1f} episodes/s, "
                  f"{images / r['wall_s'] / 1e6:.0f} MB/s of images), {r['steps']} steps; "
                  f"peak memory {r['peak_bytes'] / 1e9:.2f} GB ({r['peak_bytes'] / images:.2f}x the images)")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
