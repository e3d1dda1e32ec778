"""The co-training loop: `train(config) -> TrainSummary` (docs/TRAINING.md "Training").

One optimizer step per batch of the endless co-training stream: AdamW, a warmup + cosine schedule
(diffusers' schedule functions, as Diffusion Policy uses), gradient clipping, EMA weights, bf16 autocast
on CUDA. Resume is exact: a checkpoint holds the model, EMA, optimizer, scheduler, the loader's position
and every RNG state, and the normalizers the loader is rebuilt with, so on CPU a resumed run produces
the same loss sequence, bit for bit, as one that never stopped. A non-finite loss (or gradient norm)
stops training with one line naming the step and the last good checkpoint.
"""
from __future__ import annotations

import math
import os
import random
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.data import DataConfig, DataError, Normalizer, ReplayBuffer, make_loader
from trainer.policy import PolicyShapes, build_policy, config_to_dict
from trainer.train import ddp
from trainer.train.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    remove_stray_temps,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from trainer.train.config import TrainConfig
from trainer.train.ema import Ema, Metrics
from trainer.train.validate import split_episodes, validate, validation_loaders


class TrainingError(RuntimeError):
    """Training cannot go on (a NaN loss, a checkpoint from another setup); str() is one line."""


@dataclass
class TrainSummary:
    out: Path
    start_step: int  # the step training started (or resumed) from
    step: int  # the step it stopped at
    losses: list[float] = field(default_factory=list)  # the loss of each step run here, in order
    last_checkpoint: Path | None = None
    samples_per_s: float = 0.0  # over the steps run here, all ranks together
    validation: dict[str, float] = field(default_factory=dict)  # the last validation's metrics


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _names(stores: list[str]) -> list[str]:
    """Metric names of the datasets: the store's name without .zarr, numbered where two share one."""
    base = [Path(n).stem or f"dataset{i}" for i, n in enumerate(stores)]
    return [b if base.count(b) == 1 else f"{b}-{i}" for i, b in enumerate(base)]


def _free_cores(workers: int, d: ddp.Dist) -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, cores // d.world_size - workers)


def _scheduler(opt: torch.optim.Optimizer, config: TrainConfig) -> torch.optim.lr_scheduler.LRScheduler:
    from diffusers.optimization import (
        get_constant_schedule_with_warmup,
        get_cosine_schedule_with_warmup,
    )

    o = config.optimizer
    if o.schedule == "cosine":
        return get_cosine_schedule_with_warmup(opt, o.warmup_steps, config.steps)
    return get_constant_schedule_with_warmup(opt, o.warmup_steps)


def _check_resumable(ckpt: dict[str, Any], path: Path, policy_spec: dict[str, Any], config: TrainConfig) -> None:
    """One line if the checkpoint was written for another model: its weights would not fit."""
    theirs, ours = _without_weights_file(ckpt["policy"]), _without_weights_file(policy_spec)
    if theirs != ours:
        diff = next((k for k in ("shapes", "config") if theirs.get(k) != ours.get(k)), "config")
        raise TrainingError(f"checkpoint {path} was written for another policy ({diff} differ); resume with the "
                            f"config it was trained with, or choose another `out` folder")
    if ckpt.get("steps") is not None and ckpt["steps"] != config.steps:
        raise TrainingError(f"checkpoint {path} was trained with steps {ckpt['steps']}, the config says {config.steps} "
                            f"(the schedule spans `steps`; use --max-steps to stop earlier)")


def _without_weights_file(spec: Any) -> Any:
    """The spec minus the encoder's initial weights file: its weights are replaced by the checkpoint's,
    so a moved or deleted file does not stop a resume."""
    if not isinstance(spec, dict) or not isinstance(spec.get("config"), dict):
        return spec
    encoder = {k: v for k, v in (spec["config"].get("encoder") or {}).items() if k != "weights"}
    return {**spec, "config": {**spec["config"], "encoder": encoder}}


def _progress(total: int, start: int, main: bool) -> Any:
    if not main or not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is in the server extra: without it, progress lines instead of a bar
        return None
    return tqdm(total=total, initial=start, unit="step", dynamic_ncols=True)


def train(config: TrainConfig, *, resume: bool = False, max_steps: int | None = None,
          log: Callable[[str], None] | None = None) -> TrainSummary:
    """Train `config`'s policy; resume from the latest checkpoint in `config.out` when `resume`.

    `max_steps` stops at that step (the schedule still spans `config.steps`). Raises DataError,
    CheckpointError or TrainingError, each one line. Under torchrun every rank calls this."""
    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    d = ddp.setup(config.device)
    threads = torch.get_num_threads()
    pins: list[ReplayBuffer] = []
    try:
        data, pins = pin_datasets(config.data, d)
        return _train(replace(config, data=data), d, resume, max_steps, say if d.main else (lambda s: None))
    finally:
        for b in pins:
            b.close()
        torch.set_num_threads(threads)  # the caller's setting back (tests, notebooks)
        ddp.teardown(d)


def rebuilt_since(ckpt: dict[str, Any], data: DataConfig) -> list[str]:
    """One line per dataset whose build is not the one the checkpoint's run read (the checkpoint's
    config names it): the resumed run reads the current build, so its batches differ from those the
    first run would have drawn."""
    try:
        theirs = [s.get("build") for s in ckpt["config"]["data"]["datasets"]]
    except (KeyError, TypeError, AttributeError):
        return []  # a checkpoint from before builds
    return [f"{s.path}: rebuilt since the checkpoint (build {Path(b).name} then, {s.build.name} now); the run goes on "
            f"with the new build, so its batches are not those the first run would have drawn"
            for s, b in zip(data.datasets, theirs) if b and s.build is not None and Path(b) != s.build]


def pin_datasets(data: DataConfig, d: ddp.Dist) -> tuple[DataConfig, list[ReplayBuffer]]:
    """The data config with each dataset's current build, rank 0's for every rank, and the buffers
    that hold those builds for the run: the split, the training and validation loaders and their
    workers then read the same builds, however often `dexwild process --watch` rebuilds meanwhile."""
    mine = [ReplayBuffer(s.path, s.build) for s in data.datasets]
    builds = ddp.gather([b.build for b in mine], d)[0]
    if [b.build for b in mine] != builds:  # a rebuild between rank 0's look and ours: rank 0's
        for b in mine:
            b.close()
        mine = [ReplayBuffer(s.path, b) for s, b in zip(data.datasets, builds)]
    specs = [replace(s, build=b) for s, b in zip(data.datasets, builds)]
    return replace(data, datasets=specs), mine


def _train(config: TrainConfig, d: ddp.Dist, resume: bool, max_steps: int | None,
           say: Callable[[str], None]) -> TrainSummary:
    out = Path(config.out)
    found = list_checkpoints(out)
    if found and not resume:
        raise TrainingError(f"{out} already holds checkpoints (up to step {found[-1][0]}): pass --resume to go "
                            f"on from the latest, or choose another `out` folder")
    ckpt_path = latest_checkpoint(out) if resume else None
    if resume and ckpt_path is None:
        say(f"no checkpoint in {out}: starting from step 0")
    ckpt = load_checkpoint(ckpt_path) if ckpt_path is not None else None
    if d.main:
        for p in remove_stray_temps(out):
            say(f"removed {p.name}, left by a checkpoint write that did not finish")

    if d.device.type == "cpu":
        torch.set_num_threads(config.cpu_threads or _free_cores(config.data.num_workers, d))
    _seed_all(config.seed)
    split = split_episodes(config.data, config.validation.holdout if config.validation.every else 0.0)
    saved_norms = None
    if ckpt is not None:
        saved_norms = [Normalizer.from_dict(n) for n in ckpt["normalizers"]]
    loader = make_loader(split.train, normalizers=saved_norms, rank=d.rank)
    shapes = PolicyShapes(action_dim=loader.action_dim, state_dim=loader.state_dim, cameras=tuple(loader.cameras),
                          state_steps=config.data.proprio_horizon)
    policy = build_policy(config.policy, shapes, load_weights=ckpt is None)
    spec = policy.spec()
    policy.to(d.device)
    ema = Ema(policy, config.ema) if config.ema.enabled else None
    model = ddp.wrap(policy, d)
    o = config.optimizer
    opt = torch.optim.AdamW(policy.parameters(), lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)
    sched = _scheduler(opt, config)
    step = 0
    if ckpt is not None:
        _check_resumable(ckpt, ckpt_path, spec, config)
        try:
            policy.load_state_dict(ckpt["model"])
            if ema is not None:
                ema.load_state_dict(ckpt["ema"] if ckpt.get("ema") is not None else ckpt["model"])
            opt.load_state_dict(ckpt["optimizer"])
            sched.load_state_dict(ckpt["scheduler"])
            _apply_optimizer_config(opt, sched, config)
            loader.load_state_dict(ckpt["loader"])
        except (KeyError, RuntimeError, ValueError) as e:
            first = (str(e).splitlines() or [type(e).__name__])[0][:160]
            raise CheckpointError(f"checkpoint {ckpt_path} does not fit this run ({type(e).__name__}: {first})") from None
        step = int(ckpt["step"])
        rngs = ckpt.get("rng") or []
        if len(rngs) == d.world_size:
            set_rng_state(rngs[d.rank])
        else:  # another GPU count: the data stream continues, the noise is reseeded (resume not bit-exact)
            say(f"checkpoint has RNG states of {len(rngs)} ranks, this run has {d.world_size}: noise reseeded")
            torch.manual_seed(config.seed * 1000 + d.rank * 7919 + step)
        say(f"resumed from {ckpt_path} at step {step}")
        for line in rebuilt_since(ckpt, config.data):
            say(line)
    elif d.rank:
        torch.manual_seed(config.seed + d.rank)  # own noise per rank; the weights are rank 0's (DDP broadcasts)

    names = _names([n.name for n in loader.normalizers])
    val_loaders = (validation_loaders(split, config.data, loader.normalizers, config.validation.num_workers)
                   if d.main and config.validation.every and split.held_out else [])
    metrics = Metrics(out, step if ckpt is not None else None, config.tensorboard) if d.main else None
    stop = min(config.steps, max_steps) if max_steps is not None else config.steps
    robot_index = next((i for i, n in enumerate(loader.normalizers) if n is loader.robot_normalizer), None)
    cuda_bf16 = config.bf16 and d.device.type == "cuda"
    global_batch = config.data.batch_size * d.world_size
    summary = TrainSummary(out=out, start_step=step, step=step,
                           last_checkpoint=ckpt_path if ckpt is not None else None)

    # What inference needs of the data beside the widths: the hands, their joints, the step rate and
    # the stored images' size (of the robot dataset, whose units the policy answers in; the first one
    # for human-only runs).
    rb = loader.dataset.buffers[robot_index if robot_index is not None else 0]
    layout = {"sides": rb.sides, "joint_names": list(rb.attrs["joint_names"]), "policy_hz": float(rb.attrs["policy_hz"]),
              "image_size": rb.image_size}

    def checkpoint_state() -> dict[str, Any]:
        return {"model": policy.state_dict(), "ema": ema.state_dict() if ema is not None else None,
                "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "loader": loader.state_dict(),
                "rng": ddp.gather(rng_state(), d), "normalizers": [n.to_dict() for n in loader.normalizers],
                "robot_normalizer": robot_index, "policy": spec, "steps": config.steps,
                "config": config_to_dict(config), "world_size": d.world_size, "layout": layout}

    # A checkpoint is "good" once the loss its weights give (the next step's) is finite: a NaN at step
    # k+1 means the weights saved at step k are already bad, so the message names the one before.
    good: list[Path | None] = [ckpt_path]
    pending: list[Path | None] = [None]

    def save() -> None:
        state = checkpoint_state()  # every rank: the RNG gather is collective
        if d.main:
            summary.last_checkpoint = pending[0] = save_checkpoint(state, out, step, config.keep_checkpoints)
        ddp.barrier(d)

    def run_validation() -> None:
        if d.main and val_loaders:
            target = ema.model if ema is not None else policy
            summary.validation = validate(target, val_loaders, loader.normalizers, names, config.validation, d.device)
            metrics.log(step, summary.validation)
            say(f"step {step}: " + "  ".join(f"{k} {v:.4g}" for k, v in summary.validation.items()))
        ddp.barrier(d)

    say(f"training {config.policy.kind} on {', '.join(names)}: batch {config.data.batch_size} x {d.world_size} "
        f"rank(s) on {d.device}, step {step} to {stop}, into {out}")
    bar = _progress(stop, step, d.main)
    policy.train()
    it = iter(loader)
    t_start = t_window = time.perf_counter()
    window_steps, window_loss = 0, 0.0
    try:
        while step < stop:
            # The DataLoader draws its workers' base seed from torch's global RNG when it starts a pass;
            # forked here so that draw never shifts the training noise (a resumed run starts a pass anew).
            with torch.random.fork_rng(devices=[]):
                raw = next(it)
            batch = {k: v.to(d.device, non_blocking=True) for k, v in raw.items()}
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cuda_bf16):
                loss, info = model(batch)
            value = float(ddp.mean_over_ranks(loss.detach(), d))
            if not math.isfinite(value):
                _stop_non_finite("loss", value, step + 1, good[0], pending[0])
            if pending[0] is not None:
                good[0], pending[0] = pending[0], None
            opt.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = None
            if o.grad_clip_norm is not None:
                grad_norm = float(torch.nn.utils.clip_grad_norm_(policy.parameters(), o.grad_clip_norm))
                if not math.isfinite(grad_norm):
                    _stop_non_finite("gradient norm", grad_norm, step + 1, good[0], pending[0])
            opt.step()
            sched.step()
            step += 1
            if ema is not None:
                ema.update(policy, step)
            summary.losses.append(value)
            summary.step = step
            window_steps, window_loss = window_steps + 1, window_loss + value
            if bar is not None:
                bar.update(1)
            if step % config.log_every == 0 or step == stop:
                now = time.perf_counter()
                rate = window_steps * global_batch / max(now - t_window, 1e-9)
                row = {"train/loss": window_loss / window_steps, "train/lr": sched.get_last_lr()[0],
                       "train/samples_per_s": rate, **{f"train/{k}": v for k, v in info.items() if k != "loss"}}
                if grad_norm is not None:
                    row["train/grad_norm"] = grad_norm
                if metrics is not None:
                    metrics.log(step, row)
                if bar is not None:
                    bar.set_postfix(loss=f"{row['train/loss']:.4g}", samples_s=f"{rate:.0f}")
                else:
                    say(f"step {step}/{stop}  loss {row['train/loss']:.4g}  lr {row['train/lr']:.3g}  {rate:.1f} samples/s")
                t_window, window_steps, window_loss = now, 0, 0.0
            if config.validation.every and step % config.validation.every == 0 and step != stop:
                run_validation()
            if step % config.checkpoint_every == 0 or step == stop:
                save()
        if config.validation.every and summary.losses:
            run_validation()
    finally:
        if bar is not None:
            bar.close()
        if metrics is not None:
            metrics.close()
    elapsed = time.perf_counter() - t_start
    summary.samples_per_s = len(summary.losses) * global_batch / elapsed if summary.losses else 0.0
    say(f"stopped at step {step}; last checkpoint {summary.last_checkpoint}")
    return summary


def _stop_non_finite(what: str, value: float, step: int, good: Path | None, bad: Path | None) -> None:
    if good is not None and good.exists():
        where = f"last good checkpoint: {good}"
    else:
        where = "no good checkpoint is kept" if good is not None or bad is not None else "no checkpoint was written yet"
    if bad is not None:
        where += f" ({bad.name} holds the weights that gave it)"
    raise TrainingError(f"training stopped: the {what} is {value} at step {step}; {where}; lower optimizer.lr or "
                        f"check the data, then resume with --resume")


def _apply_optimizer_config(opt: torch.optim.Optimizer, sched: Any, config: TrainConfig) -> None:
    """The config's lr, betas and weight decay over those in a loaded optimizer state (which would
    otherwise win silently), so "lower the lr and resume" works; the same values reproduce the state's."""
    o = config.optimizer
    sched.base_lrs = [o.lr for _ in opt.param_groups]
    for group, fn in zip(opt.param_groups, sched.lr_lambdas):
        group.update(lr=o.lr * fn(sched.last_epoch), initial_lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)
    sched._last_lr = [g["lr"] for g in opt.param_groups]


__all__ = ["DataError", "TrainSummary", "TrainingError", "train"]
