"""Policy benchmark (trainer/policy): parameter counts of the paper configs, one training step on the CPU
(forward + backward + fused AdamW) for the tiny configs (batch 8) and the paper configs (batch 2), and
predict_action latency of the tiny models (batch 1: what a robot asks for), p50 / p99.

One hand, LEAP V2: 26-D actions, 2 palm cameras, 224 x 224 images (the tiny ViT too), chunk 48, DDIM 16
steps. Times are wall-clock medians after warm-up, on this machine's CPU with torch's default threads;
the machine's load average is printed beside them since other jobs may share it.

    .venv/bin/python benchmarks/bench_policy.py [--steps 10] [--paper-steps 3] [--calls 100] [--no-paper] [--threads N]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np
import torch

from trainer.policy import PolicyConfig, PolicyShapes, build_policy

SHAPES = PolicyShapes(action_dim=26, state_dim=3, cameras=("right_palm_thumb", "right_palm_pinky"))


def batch_of(b: int, size: int = 224, horizon: int = 48) -> dict[str, torch.Tensor]:
    return {"images": torch.rand(b, len(SHAPES.cameras), 3, size, size), "state": torch.randn(b, 1, SHAPES.state_dim),
            "action": torch.rand(b, horizon, SHAPES.action_dim) * 2 - 1,
            "action_mask": torch.ones(b, horizon, dtype=torch.bool)}


def millions(module: torch.nn.Module) -> str:
    return f"{sum(p.numel() for p in module.parameters()) / 1e6:.2f} M"


def step_seconds(policy, batch: dict, steps: int, warmup: int = 1) -> list[float]:
    optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-4, betas=(0.95, 0.999), fused=True)
    policy.train()
    times = []
    for i in range(warmup + steps):
        start = time.perf_counter()
        loss, _ = policy.compute_loss(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return times


def latency_ms(policy, calls: int) -> np.ndarray:
    policy.eval()
    obs = {k: v for k, v in batch_of(1).items() if k not in ("action", "action_mask")}
    for _ in range(3):
        policy.predict_action(obs)
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        policy.predict_action(obs)
        times.append(time.perf_counter() - start)
    return np.array(times) * 1e3


def load() -> str:
    return f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10, help="timed training steps of each tiny model")
    ap.add_argument("--paper-steps", type=int, default=3, help="timed training steps of each paper model")
    ap.add_argument("--calls", type=int, default=100, help="timed predict_action calls of each tiny model")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper configs")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own choice)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {load()}")

    if not args.no_paper:
        print("\nPaper configs (one hand, 2 cameras, ViT-B/16 at 224)")
        for kind in ("diffusion", "act"):
            policy = build_policy(PolicyConfig(kind=kind), SHAPES)
            vit = sum(p.numel() for p in policy.encoder.vit.parameters())
            rest = sum(p.numel() for p in policy.parameters()) - vit
            name = "U-Net + state projection" if kind == "diffusion" else "ACT (CVAE, transformer, projections)"
            print(f"  {kind:9s} parameters: ViT {vit / 1e6:.2f} M, {name} {rest / 1e6:.2f} M, total {millions(policy)}")
            times = step_seconds(policy, batch_of(2), args.paper_steps)
            print(f"  {kind:9s} training step, batch 2: median {np.median(times):.2f} s "
                  f"(min {min(times):.2f}, {len(times)} steps; {load()})")
            del policy

    print("\nTiny configs (the CPU preset: ViT dim 64, depth 2; U-Net [64, 128, 256]; ACT dim 64)")
    for kind in ("diffusion", "act"):
        policy = build_policy(PolicyConfig.tiny(kind), SHAPES)
        times = step_seconds(policy, batch_of(8), args.steps, warmup=2)
        print(f"  {kind:9s} {millions(policy)} parameters; training step, batch 8: median {np.median(times) * 1e3:.0f} ms "
              f"(min {min(times) * 1e3:.0f}) = {8 / np.median(times):.0f} samples/s ({load()})")
        ms = latency_ms(policy, args.calls)
        print(f"  {kind:9s} predict_action, batch 1: p50 {np.percentile(ms, 50):.1f} ms, p99 "
              f"{np.percentile(ms, 99):.1f} ms over {len(ms)} calls")


if __name__ == "__main__":
    main()
