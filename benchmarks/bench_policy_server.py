"""Policy server latency: `dexwild serve-policy` with the tiny diffusion and ACT policies in a subprocess,
this process the robot's client over the Unix socket, N requests of two 640x480 palm frames and the
pose history; round-trip latency p50 / p99 / mean (and the server's own inference time), the first
few requests (warm-up) left out. The policies are the tiny config's, trained for a few steps on
datasets processed from simulated episodes (their weights do not change the time). Figures are for
this machine, on CPU.

    .venv/bin/python benchmarks/bench_policy_server.py [--requests 200] [--kinds diffusion act] [--threads 1]
        [--checkpoint KIND=FILE ...]   (existing checkpoints instead of training tiny ones)
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np

from trainer.infer import PolicyClient

WARMUP = 5


def simulate(root: Path) -> dict[str, Path]:
    from app.config import load_rig_config
    from app.wiring import simulate_rig
    from trainer.process.config import ProcessConfig
    from trainer.process.runner import process_store
    from trainer.store import RawStore

    for config in ("sim-single.yaml", "sim-robot.yaml"):
        simulate_rig(load_rig_config(REPO / "configs" / config, root / "recorded"), 2, 3.0)
    RawStore(root / "store").import_recorder_data(root / "recorded")
    process_store(root / "store", ProcessConfig(), workers=0, progress=False)
    d = root / "store" / "datasets"
    return {"robot": d / "robot-right.zarr", "human": d / "human-right.zarr"}


def train_tiny(datasets: dict[str, Path], out: Path, kind: str) -> Path:
    from trainer.data import DatasetSpec
    from trainer.train import load_train_config, train

    c = load_train_config(REPO / "configs" / "train" / "tiny.yaml")
    c.data.datasets = [DatasetSpec(datasets["robot"], weight=1), DatasetSpec(datasets["human"], weight=2)]
    c.data.num_workers, c.data.batch_size, c.cpu_threads = 0, 4, 1
    c.out, c.tensorboard, c.validation.every, c.policy.kind, c.steps = out, False, 0, kind, 2
    return train(c, log=lambda _: None).last_checkpoint


def serve(checkpoint: Path, sock: Path, threads: int) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve-policy", "--checkpoint", str(checkpoint),
                             "--socket", str(sock), "--threads", str(threads)], cwd=REPO, text=True,
                            env=os.environ | {"PYTHONUNBUFFERED": "1"}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    line = proc.stdout.readline()
    if not line.startswith("serving "):
        proc.kill()
        raise SystemExit(f"the server did not start: {line}{proc.stdout.read()}")
    return proc


def measure(sock: Path, n: int) -> tuple[np.ndarray, np.ndarray, dict]:
    rng = np.random.default_rng(0)
    with PolicyClient(sock) as client:
        info = client.info()
        frames = {c: rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for c in info["cameras"]}
        pose = np.concatenate([[0.4, 0.0, 0.3], [1, 0, 0, 0, 1, 0]] * info["sides"])
        history = np.tile(pose, (info["poses_needed"], 1))
        rtt, server = [], []
        for i in range(n + WARMUP):
            t0 = time.perf_counter()
            chunk = client.predict(frames, history, 1000.0 + i / info["hz"])
            if i >= WARMUP:
                rtt.append(time.perf_counter() - t0)
                server.append(chunk.inference_s)
    return np.array(rtt) * 1000, np.array(server) * 1000, info


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--requests", type=int, default=200)
    p.add_argument("--kinds", nargs="+", default=["diffusion", "act"], choices=["diffusion", "act"])
    p.add_argument("--threads", type=int, default=1, help="the server's torch threads (default 1)")
    p.add_argument("--checkpoint", nargs="*", default=[], metavar="KIND=FILE")
    args = p.parse_args()
    given = dict(c.split("=", 1) for c in args.checkpoint)
    with tempfile.TemporaryDirectory(prefix="dxbench", dir="/tmp") as tmp:
        root = Path(tmp)
        checkpoints = {k: Path(given[k]) for k in args.kinds if k in given}
        if len(checkpoints) < len(args.kinds):
            print("simulating and processing datasets, training the tiny policies for 2 steps ...", flush=True)
            datasets = simulate(root)
            for k in args.kinds:
                checkpoints.setdefault(k, train_tiny(datasets, root / k, k))
        print(f"{args.requests} requests each (after {WARMUP} warm-up), 2 x 640x480 RGB frames, server torch threads "
              f"{args.threads}, client in this process, server in another, over a Unix socket; load now "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        for kind in args.kinds:
            sock = root / f"{kind}.sock"
            proc = serve(checkpoints[kind], sock, args.threads)
            try:
                rtt, inf, info = measure(sock, args.requests)
            finally:
                proc.send_signal(signal.SIGTERM)
                proc.wait(timeout=60)
            print(f"{kind:9s} horizon {info['horizon']:3d}: round trip p50 {np.percentile(rtt, 50):7.2f} ms  p99 "
                  f"{np.percentile(rtt, 99):7.2f} ms  mean {rtt.mean():7.2f} ms | server inference p50 "
                  f"{np.percentile(inf, 50):7.2f} ms  p99 {np.percentile(inf, 99):7.2f} ms  (n = {len(rtt)}; "
                  f"30 Hz leaves 33.3 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
