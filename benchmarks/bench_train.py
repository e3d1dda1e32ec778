"""Training throughput: the tiny config end to end on CPU next to loading alone, and the paper configs'
parameter counts and one-step time.

    .venv/bin/python benchmarks/bench_train.py [--steps 30] [--workers 1] [--paper-batch 2] [--skip-paper]

Loading must keep ahead of training: the loader's samples/s (workers, augmentation, JPEG decode) should be
>= 3x the samples/s of the training step, so the GPU (or CPU) never waits for data. The datasets are
simulated and processed first (sim-single: human, sim-robot: robot; ~20 s). The paper configs are timed on
synthetic batches of the paper's shapes (2 palm cameras, 224 px, chunk 48, 26-D actions): forward + backward
+ AdamW step, bf16 autocast on CUDA.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def make_datasets(root: Path, episodes: int) -> Path:
    from app.config import load_rig_config
    from app.wiring import simulate_rig
    from trainer.process.config import ProcessConfig
    from trainer.process.runner import process_store
    from trainer.store import RawStore

    for config in ("sim-single.yaml", "sim-robot.yaml"):
        simulate_rig(load_rig_config(REPO / "configs" / config, root / "recorded"), episodes, 4.0)
    RawStore(root / "store").import_recorder_data(root / "recorded")
    process_store(root / "store", ProcessConfig(), workers=0, progress=False)
    return root / "store" / "datasets"


def tiny(root: Path, datasets: Path, steps: int, workers: int) -> None:
    from trainer.data import DatasetSpec, make_loader
    from trainer.train import load_train_config, train

    c = load_train_config(REPO / "configs" / "train" / "tiny.yaml")
    c.data.datasets = [DatasetSpec(datasets / "robot-right.zarr", weight=1),
                       DatasetSpec(datasets / "human-right.zarr", weight=2)]
    c.data.num_workers, c.out, c.tensorboard, c.validation.every, c.log_every = workers, root / "run", False, 0, 10**6
    c.checkpoint_every = 10**6
    loader = make_loader(c.data)
    it = iter(loader)
    next(it)  # the workers' start (forkserver) is not loading
    t = time.perf_counter()
    for _ in range(steps):
        next(it)
    load_rate = steps * c.data.batch_size / (time.perf_counter() - t)
    del it, loader
    s = train(c, max_steps=steps, log=lambda _: None)  # includes its loader's start: a lower bound
    from trainer.train.ddp import Dist
    from trainer.train.loop import _free_cores

    print(f"tiny diffusion, batch {c.data.batch_size}, {c.data.image_size} px, {workers} worker(s), "
          f"{c.cpu_threads or _free_cores(workers, Dist())} torch thread(s) in training:")
    print(f"  loading alone      {load_rate:8.1f} samples/s")
    print(f"  training end2end   {s.samples_per_s:8.1f} samples/s  (loading / training = {load_rate / s.samples_per_s:.1f}x,"
          f" target >= 3x)")


def paper(batch: int) -> None:
    from trainer.policy import PolicyConfig, PolicyShapes, build_policy

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    shapes = PolicyShapes(action_dim=26, state_dim=3, cameras=("right_palm_pinky", "right_palm_thumb"))
    g = torch.Generator().manual_seed(0)
    b = {"images": torch.rand(batch, 2, 3, 224, 224, generator=g), "state": torch.rand(batch, 1, 3, generator=g) * 2 - 1,
         "action": torch.rand(batch, 48, 26, generator=g) * 2 - 1, "action_mask": torch.ones(batch, 48, dtype=torch.bool)}
    b = {k: v.to(device) for k, v in b.items()}
    for kind in ("diffusion", "act"):
        policy = build_policy(PolicyConfig(kind=kind), shapes).to(device).train()
        n = sum(p.numel() for p in policy.parameters())
        opt = torch.optim.AdamW(policy.parameters(), lr=3e-4, betas=(0.95, 0.999), weight_decay=1e-6)
        times = []
        for i in range(3):
            if device.type == "cuda":
                torch.cuda.synchronize()
            t = time.perf_counter()
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda"):
                loss, _ = policy.compute_loss(b)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
            opt.step()
            if device.type == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t)
        best = min(times[1:])  # the first step warms up allocators and kernels
        print(f"paper {kind:9s}: {n / 1e6:7.1f} M parameters; one step at batch {batch} on {device}: {best * 1e3:8.1f} ms "
              f"({batch / best:.1f} samples/s)")
        del policy, opt


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--paper-batch", type=int, default=2, help="batch of the paper-config step (256 on a GPU)")
    p.add_argument("--skip-tiny", action="store_true")
    p.add_argument("--skip-paper", action="store_true")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if not a.skip_tiny:
            tiny(Path(tmp), make_datasets(Path(tmp), a.episodes), a.steps, a.workers)
    if not a.skip_paper:
        paper(a.paper_batch)


if __name__ == "__main__":
    main()
