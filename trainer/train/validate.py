"""Validation on held-out episodes: the split, the loss, and the action error of sampled chunks in robot units.

The split: the last `holdout` share of each dataset's episodes (of those the config lists) is held out;
training never sees them. Each held-out part gets its own ordered, unaugmented loader normalized with its
dataset's training normalizer, so a dataset's metrics are its own: `val/<dataset>/loss`, and for robot
datasets the error of the sampled (EMA) policy's chunks after undoing the normalization, i.e. in the
robot's units: position (m), rotation (degrees, the angle between the 6-D rotations' matrices) and hand
joints (rad, mean absolute), over real chunk steps.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from trainer.data import (
    CoTrainingLoader,
    DataConfig,
    DatasetSpec,
    Normalizer,
    ReplayBuffer,
    make_loader,
)
from trainer.policy import Policy
from trainer.train.config import ValidationConfig


@dataclass
class Split:
    train: DataConfig
    held_out: list[tuple[int, DatasetSpec]]  # (index in the training config, held-out spec)


def split_episodes(data: DataConfig, holdout: float) -> Split:
    """Training config without the held-out episodes, and the held-out specs; DataError for a bad path."""
    train_specs, held = [], []
    for i, spec in enumerate(data.datasets):
        episodes = spec.episodes if spec.episodes is not None else list(range(ReplayBuffer(spec.path, spec.build).n_episodes))
        n_out = min(max(1, math.floor(len(episodes) * holdout + 0.5)), len(episodes) - 1) if holdout > 0 else 0
        keep, out = episodes[: len(episodes) - n_out], episodes[len(episodes) - n_out:]
        train_specs.append(dataclasses.replace(spec, episodes=keep if n_out else spec.episodes))
        if out:
            held.append((i, dataclasses.replace(spec, episodes=out, weight=1.0)))
    return Split(dataclasses.replace(data, datasets=train_specs), held)


def validation_loaders(split: Split, data: DataConfig, normalizers: list[Normalizer], num_workers: int,
                       ) -> list[tuple[int, CoTrainingLoader]]:
    out = []
    for i, spec in split.held_out:
        cfg = dataclasses.replace(data, datasets=[spec], num_workers=num_workers)
        out.append((i, make_loader(cfg, train=False, normalizers=[normalizers[i]])))
    return out


def _rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) the first two rows of R -> (..., 3, 3), Gram-Schmidt (a prediction is never exactly orthonormal)."""
    a, b = x[..., :3], x[..., 3:6]
    r1 = torch.nn.functional.normalize(a, dim=-1)
    r2 = torch.nn.functional.normalize(b - (r1 * b).sum(-1, keepdim=True) * r1, dim=-1)
    return torch.stack([r1, r2, torch.cross(r1, r2, dim=-1)], dim=-2)


def action_errors(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, hands: int) -> dict[str, torch.Tensor]:
    """Sums over real steps (and the step count) of position / rotation / joint errors, unnormalized chunks."""
    per = pred.shape[-1] // hands
    m = mask.reshape(-1)
    p, t = pred.reshape(-1, hands, per)[m].double(), target.reshape(-1, hands, per)[m].double()
    pos = (p[..., :3] - t[..., :3]).norm(dim=-1)
    rel = _rot6d_to_matrix(p[..., 3:9]).transpose(-1, -2) @ _rot6d_to_matrix(t[..., 3:9])
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    rot = torch.rad2deg(torch.arccos(cos))
    joints = (p[..., 9:] - t[..., 9:]).abs().mean(-1)
    return {"pos_err_m": pos.sum(), "rot_err_deg": rot.sum(), "joint_err_rad": joints.sum(),
            "n": torch.tensor(float(pos.numel()), dtype=torch.float64)}


@torch.no_grad()
def validate(policy: Policy, loaders: list[tuple[int, CoTrainingLoader]], normalizers: list[Normalizer],
             names: list[str], config: ValidationConfig, device: torch.device) -> dict[str, float]:
    """Metrics of `policy` (put in eval mode for the pass) on each held-out part; training's RNG untouched."""
    was_training = policy.training
    policy.eval()
    out: dict[str, float] = {}
    losses: list[float] = []
    try:
        # fork_rng: the validation noise comes from its own seed and the training stream continues as
        # if validation never ran, so a resumed run (which may validate at other steps) stays exact.
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            torch.manual_seed(config.seed)
            gen = torch.Generator(device=device).manual_seed(config.seed)
            for i, loader in loaders:
                total, count = 0.0, 0
                errs: dict[str, torch.Tensor] = {}
                norm, hands = normalizers[i], len(loader.dataset.buffers[0].sides)
                for b, batch in enumerate(loader):
                    if config.max_batches and b >= config.max_batches:
                        break
                    batch = {k: v.to(device) for k, v in batch.items()}
                    loss, _ = policy.compute_loss(batch)
                    n = batch["action"].shape[0]
                    total, count = total + float(loss) * n, count + n
                    if b < config.sample_batches and loader.dataset.embodiments[0] == "robot":
                        obs = {k: v for k, v in batch.items() if k not in ("action", "action_mask")}
                        pred = norm.unnormalize("action", policy.predict_action(obs, generator=gen).float())
                        target = norm.unnormalize("action", batch["action"])
                        for k, v in action_errors(pred, target, batch["action_mask"], hands).items():
                            errs[k] = errs.get(k, 0) + v.cpu()
                name = names[i]
                out[f"val/{name}/loss"] = total / max(count, 1)
                losses.append(out[f"val/{name}/loss"])
                if errs and float(errs["n"]) > 0:
                    for k in ("pos_err_m", "rot_err_deg", "joint_err_rad"):
                        out[f"val/{name}/{k}"] = float(errs[k] / errs["n"])
    finally:
        policy.train(was_training)
    if losses:
        out["val/loss"] = sum(losses) / len(losses)
    return out
