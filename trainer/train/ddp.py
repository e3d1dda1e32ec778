"""Distributed data parallel under torchrun: torch.distributed's env:// rendezvous, gloo on CPU, nccl on CUDA.

No home-made distribution: torchrun sets RANK, LOCAL_RANK, WORLD_SIZE, MASTER_ADDR/PORT; every rank
builds the same model (DistributedDataParallel broadcasts rank 0's weights and averages gradients),
draws its own batches (make_loader(rank=...): its own stream, the exact robot:human ratio within
each rank's batch), and only rank 0 writes checkpoints and metrics.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.distributed as dist
from torch import nn


class DeviceError(RuntimeError):
    """The configured device is not there; str() is one line."""


@dataclass
class Dist:
    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise DeviceError("device: cuda asked for, but torch sees no CUDA device (set device: cpu or auto)")
    if name == "cuda" or (name == "auto" and torch.cuda.is_available()):
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def setup(device: str) -> Dist:
    """The process's rank and device; initialises the process group when torchrun started several."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local_rank)
    if world <= 1:
        return Dist(device=dev)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo", init_method="env://")
    return Dist(dist.get_rank(), local_rank, dist.get_world_size(), dev)


def teardown(d: Dist) -> None:
    if d.enabled and dist.is_initialized():
        dist.destroy_process_group()


class LossModule(nn.Module):
    """forward(batch) = policy.compute_loss(batch): DDP syncs gradients of what runs through its forward."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, torch.Tensor]) -> Any:
        return self.policy.compute_loss(batch)


def wrap(policy: nn.Module, d: Dist) -> nn.Module:
    module = LossModule(policy)
    if not d.enabled:
        return module
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(module, device_ids=[d.device.index] if d.device.type == "cuda" else None)


def mean_over_ranks(value: torch.Tensor, d: Dist) -> torch.Tensor:
    """The mean of a scalar over ranks (every rank gets it, so all stop together on a NaN)."""
    if not d.enabled:
        return value
    v = value.detach().float().clone()
    dist.all_reduce(v, op=dist.ReduceOp.SUM)  # SUM then divide: gloo has no AVG
    return v / d.world_size


def gather(obj: Any, d: Dist) -> list[Any]:
    """`obj` of every rank, in rank order (e.g. RNG states for an exact resume)."""
    if not d.enabled:
        return [obj]
    out: list[Any] = [None] * d.world_size
    dist.all_gather_object(out, obj)
    return out


def barrier(d: Dist) -> None:
    if d.enabled:
        dist.barrier()
