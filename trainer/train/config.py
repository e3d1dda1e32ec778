"""The training config: data, policy, optimizer, schedule, EMA, validation, checkpoints (docs/TRAINING.md "Training").

Loaded from YAML by yamlconfig (one-line `file:line: field: problem` errors). Defaults are the paper's
(Table of hyperparameters, DESIGN.md of the project brief, "Policy defaults"): AdamW lr 3e-4, betas (0.95, 0.999),
cosine schedule with 2000 warmup steps, 70000 steps, batch 256 (the data section's `batch_size`).
Relative paths in the file (datasets, out, encoder weights) are relative to the file's folder, as in
the rig configs, so a config works from any working directory.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from trainer.data import DataConfig
from trainer.policy import PolicyConfig
from yamlconfig import ConfigValueError, load_yaml_dataclass


@dataclass
class OptimizerConfig:
    lr: float = 3e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6  # Diffusion Policy's AdamW weight decay for the U-Net
    warmup_steps: int = 2000
    schedule: Literal["cosine", "constant"] = "cosine"  # cosine: to 0 at `steps`, after a linear warmup
    grad_clip_norm: float | None = 1.0  # None: no clipping

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ConfigValueError("lr", f"must be > 0, got {self.lr!r}")
        if not all(0 <= b < 1 for b in self.betas):
            raise ConfigValueError("betas", f"each must be in [0, 1), got {list(self.betas)}")
        if self.weight_decay < 0:
            raise ConfigValueError("weight_decay", f"must be >= 0, got {self.weight_decay!r}")
        if self.warmup_steps < 0:
            raise ConfigValueError("warmup_steps", f"must be >= 0, got {self.warmup_steps!r}")
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0:
            raise ConfigValueError("grad_clip_norm", f"must be > 0 (or null: no clipping), got {self.grad_clip_norm!r}")


@dataclass
class EmaConfig:
    """EMA of the weights with Diffusion Policy's warm-up: decay = 1 - (1 + step / inv_gamma) ** -power,
    clamped to [min_decay, max_decay] (its EMAModel's defaults: power 0.75, inv_gamma 1, max 0.9999)."""

    enabled: bool = True
    power: float = 0.75
    inv_gamma: float = 1.0
    min_decay: float = 0.0
    max_decay: float = 0.9999
    update_after_step: int = 0

    def __post_init__(self) -> None:
        if not self.power > 0 or not self.inv_gamma > 0:
            raise ConfigValueError("power", f"power and inv_gamma must be > 0, got {self.power!r}, {self.inv_gamma!r}")
        if not 0 <= self.min_decay <= self.max_decay < 1:
            raise ConfigValueError("max_decay", f"need 0 <= min_decay <= max_decay < 1, got {self.min_decay!r}, "
                                                f"{self.max_decay!r}")


@dataclass
class ValidationConfig:
    """Held-out episodes: the last `holdout` share of each dataset's episodes (at least one episode
    when `holdout` > 0 and the dataset has two or more) never enter training."""

    holdout: float = 0.1
    every: int = 1000  # steps between validations (0: never; also run once at the end when > 0)
    max_batches: int = 8  # batches of the ordered held-out pass used for the loss (0: all)
    sample_batches: int = 2  # of those, batches whose chunks are sampled for the action error
    seed: int = 0  # noise of the validation loss and of the sampled chunks (repeatable, apart from training's)
    num_workers: int = 2  # loader workers of each held-out part (rank 0 only)

    def __post_init__(self) -> None:
        if not 0 <= self.holdout < 1:
            raise ConfigValueError("holdout", f"must be in [0, 1), got {self.holdout!r}")
        for name in ("every", "max_batches", "sample_batches", "num_workers"):
            if getattr(self, name) < 0:
                raise ConfigValueError(name, f"must be >= 0, got {getattr(self, name)!r}")


@dataclass
class TrainConfig:
    data: DataConfig
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    out: Path = Path("runs/train")  # checkpoints, metrics.csv, TensorBoard events
    steps: int = 70000  # optimizer steps; the schedule spans them (`--max-steps` stops earlier without changing it)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    ema: EmaConfig = field(default_factory=EmaConfig)
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    checkpoint_every: int = 5000  # steps; a checkpoint is also written when training stops
    keep_checkpoints: int = 3  # the last K are kept
    log_every: int = 50  # steps between metrics rows and progress lines
    tensorboard: bool = True
    seed: int = 0  # model init and the training noise (the data's own seed is data.seed)
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto: CUDA when available
    bf16: bool = True  # bf16 autocast, on CUDA only (CPU runs stay float32, and exactly repeatable)
    # torch threads of a CPU training process; None: the cores the loader's workers leave (at least 1).
    # Measured on 2 busy cores: torch's OpenMP threads competing with one worker made training 30x slower.
    cpu_threads: int | None = None

    def __post_init__(self) -> None:
        if self.cpu_threads is not None and self.cpu_threads < 1:
            raise ConfigValueError("cpu_threads", f"must be >= 1 (or null), got {self.cpu_threads!r}")
        for name, lo in (("steps", 1), ("checkpoint_every", 1), ("keep_checkpoints", 1), ("log_every", 1)):
            if getattr(self, name) < lo:
                raise ConfigValueError(name, f"must be >= {lo}, got {getattr(self, name)!r}")

    def validate(self) -> None:
        # Cross-section checks: the policy is built for the data's chunk and image size.
        if self.policy.horizon != self.data.action_horizon:
            raise ConfigValueError("policy.horizon", f"{self.policy.horizon} differs from data.action_horizon "
                                                     f"{self.data.action_horizon} (set both to the chunk length)")
        if self.policy.encoder.image_size != self.data.image_size:
            raise ConfigValueError("policy.encoder.image_size", f"{self.policy.encoder.image_size} differs from "
                                   f"data.image_size {self.data.image_size}")


def _from(base: Path, p: Path) -> Path:
    return Path(os.path.normpath(base / p.expanduser()))


def load_train_config(path: str | os.PathLike[str]) -> TrainConfig:
    """The config of `path`, its relative paths resolved against the file's folder; ConfigError (one line)."""
    config = load_yaml_dataclass(TrainConfig, path)
    base = Path(path).absolute().parent
    for spec in config.data.datasets:
        spec.path = _from(base, spec.path)
    config.out = _from(base, config.out)
    if config.policy.encoder.weights is not None:
        config.policy.encoder.weights = _from(base, config.policy.encoder.weights)
    return config
