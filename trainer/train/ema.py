"""EMA weights (the ones validated and served) and the metrics sinks (CSV, TensorBoard)."""
from __future__ import annotations

import copy
import csv
import time
from pathlib import Path
from typing import Any

import torch
from torch import nn

from trainer.train.config import EmaConfig


class Ema:
    """An exponential moving average of a model's weights with Diffusion Policy's warm-up schedule:
    decay(step) = 1 - (1 + step / inv_gamma) ** -power, clamped to [min_decay, max_decay], 0 for the
    first update (its EMAModel's formula, a fact; the code is ours). Buffers are copied, not averaged."""

    def __init__(self, model: nn.Module, config: EmaConfig) -> None:
        self.config = config
        self.model = copy.deepcopy(model).eval().requires_grad_(False)

    def decay(self, step: int) -> float:
        c = self.config
        s = max(0, step - c.update_after_step - 1)
        if s <= 0:
            return 0.0
        return max(c.min_decay, min(1 - (1 + s / c.inv_gamma) ** -c.power, c.max_decay))

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        """Fold `model`'s weights in after optimizer step number `step` (1-based)."""
        d = self.decay(step)
        for e, p in zip(self.model.parameters(), model.parameters()):
            if p.dtype.is_floating_point:
                e.mul_(d).add_(p.detach(), alpha=1 - d)
            else:
                e.copy_(p)
        for e, b in zip(self.model.buffers(), model.buffers()):
            e.copy_(b)

    def state_dict(self) -> dict[str, Any]:
        return self.model.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state)


class Metrics:
    """Rows `step,time,name,value` in `<out>/metrics.csv` (long format: train and validation metrics
    with different names share one file), and the same scalars to TensorBoard under `<out>/tensorboard`.
    On resume from step k, rows and events after k (written after the checkpoint, then lost) are dropped,
    so the files show one history."""

    def __init__(self, out: Path, resume_step: int | None, tensorboard: bool) -> None:
        out.mkdir(parents=True, exist_ok=True)
        self.path = out / "metrics.csv"
        if resume_step is not None and self.path.exists():
            with open(self.path, newline="") as f:
                rows = [r for r in csv.reader(f)]
            keep = [r for r in rows[1:] if len(r) == 4 and r[0].isdigit() and int(r[0]) <= resume_step]
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerows([["step", "time", "name", "value"], *keep])
        elif resume_step is None or not self.path.exists():
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerow(["step", "time", "name", "value"])
        self._file = open(self.path, "a", newline="")  # noqa: SIM115 - held open for the run, closed by close()
        self._csv = csv.writer(self._file)
        self.tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            # purge_step: TensorBoard hides events past the resumed step from the earlier run.
            self.tb = SummaryWriter(str(out / "tensorboard"), purge_step=resume_step + 1 if resume_step else None)

    def log(self, step: int, values: dict[str, float]) -> None:
        now = f"{time.time():.3f}"
        for name, v in values.items():
            self._csv.writerow([step, now, name, repr(float(v))])  # repr: the exact float, for comparisons
            if self.tb is not None:
                self.tb.add_scalar(name, v, step)
        self._file.flush()

    def close(self) -> None:
        self._file.close()
        if self.tb is not None:
            self.tb.close()
