"""Training checkpoints: written atomically, the last K kept, refused with one line when foreign or damaged.

A checkpoint is one torch.save file `<out>/checkpoints/step-<NNNNNNNN>.pt` holding everything an exact
resume needs (model, EMA, optimizer, scheduler, loader/sampler state, the RNG states of python, numpy
and torch per rank, the step), and what inference needs (the policy spec, the normalizers, which one is
the robot's, the configs). Written to `<name>.tmp`, fsynced, then os.replace'd over the final name and
the folder fsynced: a SIGKILL or power cut mid-write leaves at most a stray .tmp, never a half file
under a checkpoint's name, so the previous checkpoint stays the latest loadable one.
Loaded with `weights_only=True`: a checkpoint is data, a downloaded file runs no code.
"""
from __future__ import annotations

import os
import random
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT = "dexwild-train-checkpoint"
VERSION = 1
NAME = re.compile(r"^step-(\d{8,})\.pt$")


class CheckpointError(RuntimeError):
    """A checkpoint cannot be written or read; str() is one line saying what to do."""


def checkpoint_dir(out: Path) -> Path:
    return Path(out) / "checkpoints"


def checkpoint_path(out: Path, step: int) -> Path:
    return checkpoint_dir(out) / f"step-{step:08d}.pt"


def list_checkpoints(out: Path) -> list[tuple[int, Path]]:
    """(step, path) of the complete checkpoints in `out`, oldest first (stray .tmp files are not)."""
    d = checkpoint_dir(out)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := NAME.match(p.name)) and p.is_file()]
    return sorted(found)


def latest_checkpoint(out: Path) -> Path | None:
    found = list_checkpoints(out)
    return found[-1][1] if found else None


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:  # a platform without directory fds: the rename is still atomic
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_checkpoint(state: Mapping[str, Any], out: Path, step: int, keep: int) -> Path:
    """Write `state` as the checkpoint of `step` atomically; then delete all but the last `keep`."""
    path = checkpoint_path(out, step)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    payload = {"format": FORMAT, "version": VERSION, "step": int(step), **state}
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise CheckpointError(f"cannot write checkpoint {path}: {e.strerror or e} (free disk space or "
                              f"choose another `out` folder)") from None
    for _, old in list_checkpoints(out)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def remove_stray_temps(out: Path) -> list[Path]:
    """Delete the .tmp files a killed write left behind (never a complete checkpoint)."""
    d = checkpoint_dir(out)
    stray = sorted(d.glob("step-*.pt.tmp")) if d.is_dir() else []
    for p in stray:
        p.unlink(missing_ok=True)
    return stray


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint's dict; CheckpointError (one line) for a missing, truncated or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - truncated zip, pickle of code, not torch at all: same advice
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
        raise CheckpointError(f"checkpoint {path} is unreadable ({type(e).__name__}: {first}); it is truncated or "
                              f"not a torch file: resume from an earlier one or start afresh") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not a dexwild training checkpoint (no format "
                              f"{FORMAT!r}): give a file written by `dexwild train`")
    if data.get("version") != VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {data.get('version')!r}; this dexwild reads "
                              f"version {VERSION} (use the dexwild version that wrote it)")
    missing = [k for k in ("step", "model", "policy", "normalizers") if k not in data]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {', '.join(missing)} (a damaged checkpoint)")
    return data


# -- RNG states: plain data (lists, tensors), so that weights_only loading accepts them ---------------------
def rng_state() -> dict[str, Any]:
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    state: dict[str, Any] = {"python": random.getstate(), "numpy": [kind, keys.tolist(), pos, has_gauss, gauss],
                             "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    try:
        version, internal, gauss = state["python"]
        random.setstate((version, tuple(internal), gauss))
        kind, keys, pos, has_gauss, cached = state["numpy"]
        np.random.set_state((kind, np.asarray(keys, np.uint32), pos, has_gauss, cached))
        torch.set_rng_state(state["torch"])
        if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(state["cuda"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint RNG state malformed ({type(e).__name__}: {e}); a damaged checkpoint") from None
