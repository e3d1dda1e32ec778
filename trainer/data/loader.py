"""The co-training data: a torch Dataset over (dataset index, step index) and the DataLoader factory.

`make_loader(config)` opens every dataset (checking that they can be trained on together), fits one
Normalizer per dataset over its valid samples, and returns a CoTrainingLoader: an endless stream of
batches whose robot share is exact (sampler.py), loaded by worker processes that read the JPEGs
straight from the stores and decode them with OpenCV. With `train=False` it is one ordered pass
over every valid sample, without augmentation (validation), normalized with the normalizers given.
The batch layout is the co-training interface's (docs/TRAINING.md, "Data").
"""
from __future__ import annotations

import multiprocessing
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from trainer.data.augment import AugmentConfig, sample_images
from trainer.data.normalize import Normalizer, fit_normalizer
from trainer.data.replay import DataError, ReplayBuffer
from trainer.data.sampler import HUMAN, ROBOT, CoTrainingSampler
from trainer.data.samples import action_chunk, sample_starts, state_rows
from yamlconfig import ConfigValueError

EMBODIMENT_CODE = {HUMAN: 0, ROBOT: 1}


@dataclass
class DatasetSpec:
    path: Path
    embodiment: Literal["human", "robot"] | None = None  # None: the dataset's own; given: must match it
    weight: float = 1.0  # share inside its embodiment (robot vs human by summed weights); 0: not drawn
    episodes: list[int] | None = None  # episode indices to use (e.g. the training split); None: all
    # The build of `path` to read (docs/FORMAT.md, "Builds"): a training run sets it once, so that its
    # split, loaders, workers and ranks all read one build; None: the one `path` names when opened.
    build: Path | None = None

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if not self.weight >= 0:
            raise ConfigValueError("weight", f"must be >= 0, got {self.weight!r}")


@dataclass
class DataConfig:
    datasets: list[DatasetSpec]
    batch_size: int = 256
    action_horizon: int = 48  # Ta, the chunk length (paper: 48)
    proprio_horizon: int = 1  # rows of data/state per sample; each row already holds `history` steps
    image_size: int = 224
    cameras: list[str] | None = None  # None: the datasets' cameras (all must have the same ones)
    augmentation: AugmentConfig = field(default_factory=AugmentConfig)
    num_workers: int = 4
    prefetch_factor: int = 2  # batches each worker loads ahead
    seed: int = 0
    pin_memory: bool | None = None  # None: when CUDA is available
    # None: forkserver where the platform has it, else spawn. Not fork by default: a worker forked
    # after the parent used OpenCV's thread pool (processing, a decode) deadlocks in its first cv2 call.
    multiprocessing_context: Literal["fork", "spawn", "forkserver"] | None = None
    uint8_images: bool = False  # leave images uint8 (0..255) for the caller to scale on the GPU

    def __post_init__(self) -> None:
        self.datasets = [d if isinstance(d, DatasetSpec) else DatasetSpec(**d) for d in self.datasets]
        if not self.datasets:
            raise ConfigValueError("datasets", "list at least one dataset")
        for name, lo, hi in (("batch_size", 1, 1 << 16), ("action_horizon", 1, 1024), ("proprio_horizon", 1, 64),
                             ("image_size", 16, 1024), ("num_workers", 0, 256), ("prefetch_factor", 1, 64)):
            if not lo <= getattr(self, name) <= hi:
                raise ConfigValueError(name, f"must be between {lo} and {hi}, got {getattr(self, name)!r}")


def _context(name: str | None) -> Any:
    name = name or ("forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn")
    ctx = multiprocessing.get_context(name)
    if name == "forkserver":
        # The server imports the loader (torch, OpenCV, zarr) once, idle, so each worker forks from it
        # ready in a moment instead of importing torch itself (seconds). Only before the server starts.
        ctx.set_forkserver_preload(["trainer.data.loader"])
    return ctx


def _worker_init(_: int) -> None:
    cv2.setNumThreads(1)  # one decode thread per worker: the workers are the parallelism


class CoTrainingDataset(Dataset):
    """Samples of several datasets. Key: (dataset index, step index, augmentation seed) from the
    sampler, or a flat int (an ordered pass: the valid starts of dataset 0, then 1, ..., unaugmented)."""

    def __init__(self, buffers: list[ReplayBuffer], embodiments: list[str], starts: list[np.ndarray],
                 normalizers: list[Normalizer], config: DataConfig, cameras: list[str]) -> None:
        self.buffers, self.embodiments, self.starts = buffers, embodiments, starts
        self.normalizers, self.cameras = normalizers, cameras
        self.action_horizon, self.proprio_horizon = config.action_horizon, config.proprio_horizon
        self.image_size, self.augment = config.image_size, config.augmentation
        self._flat = np.cumsum([0] + [len(s) for s in starts])

    def __len__(self) -> int:
        return int(self._flat[-1])

    def __getitem__(self, key: int | tuple[int, int, int]) -> dict[str, torch.Tensor]:
        if isinstance(key, (int, np.integer)):
            if not 0 <= key < len(self):
                raise IndexError(key)
            d = int(np.searchsorted(self._flat, key, side="right") - 1)
            return self.sample(d, int(self.starts[d][key - self._flat[d]]), None)
        d, step, seed = key
        return self.sample(int(d), int(step), int(seed))

    def sample(self, d: int, t: int, seed: int | None) -> dict[str, torch.Tensor]:
        """Sample at step t of dataset d: augmented from `seed`, or the evaluation view if None."""
        buf, norm = self.buffers[d], self.normalizers[d]
        ends, valid = buf.episode_ends, buf.array("valid")
        action, mask = action_chunk(buf.array("ee_pose"), buf.array("hand_joints"), valid, ends, t,
                                    self.action_horizon, len(buf.sides))
        state = state_rows(buf.array("state"), np.array([t]), ends, self.proprio_horizon)[0]
        images = sample_images([buf.image_array(c, t) for c in self.cameras],
                               [f"{buf.path} {c} step {t}" for c in self.cameras], self.image_size, self.augment, seed)
        return {
            "images": images,
            "state": torch.from_numpy(np.asarray(norm.normalize("state", state), np.float32)),
            "action": torch.from_numpy(np.asarray(norm.normalize("action", action), np.float32)),
            "action_mask": torch.from_numpy(mask),
            "embodiment": torch.tensor(EMBODIMENT_CODE[self.embodiments[d]], dtype=torch.int64),
            "dataset": torch.tensor(d, dtype=torch.int64),
        }


def _check_compatible(buffers: list[ReplayBuffer], embodiments: list[str], cameras: list[str] | None) -> list[str]:
    """DataError (one line) unless every dataset has the same hands, dims and cameras; the cameras."""
    robots = [i for i, e in enumerate(embodiments) if e == ROBOT]
    ref = robots[0] if robots else 0  # the robot's layout is the one the policy must output
    r = buffers[ref]

    def name(i: int) -> str:
        return f"{embodiments[i]} dataset {buffers[i].path}"

    for i, b in enumerate(buffers):
        if b.action_dim != r.action_dim:
            raise DataError(f"action dims differ: {name(ref)} has {r.action_dim}-D actions, {name(i)} has "
                            f"{b.action_dim}-D (co-train datasets of the same hands and robot hand model)")
        if b.state_dim != r.state_dim:
            raise DataError(f"state dims differ: {name(ref)} has {r.state_dim}-D states, {name(i)} has "
                            f"{b.state_dim}-D (process them with the same history settings)")
        if b.sides != r.sides or list(b.attrs["joint_names"]) != list(r.attrs["joint_names"]):
            raise DataError(f"hands differ: {name(ref)} is {r.sides} {r.attrs.get('hand')}, {name(i)} is "
                            f"{b.sides} {b.attrs.get('hand')} (co-train datasets of the same hands)")
    if cameras is None:
        for i, b in enumerate(buffers):
            if b.cameras != r.cameras:
                raise DataError(f"cameras differ: {name(ref)} has [{', '.join(r.cameras)}], {name(i)} has "
                                f"[{', '.join(b.cameras)}] (set the data config's cameras to ones they all have)")
        return r.cameras
    for i, b in enumerate(buffers):
        missing = [c for c in cameras if c not in b.cameras]
        if missing:
            raise DataError(f"cameras differ: {name(i)} has no {', '.join(missing)} (it has "
                            f"[{', '.join(b.cameras)}]; set the data config's cameras to ones they all have)")
    return list(cameras)


def open_datasets(config: DataConfig) -> tuple[list[ReplayBuffer], list[str], list[np.ndarray], list[str]]:
    """The datasets' buffers, embodiments, valid sample starts and the cameras used; DataError if any
    is missing, is not a dexwild dataset, disagrees with another or has no valid samples."""
    buffers = [ReplayBuffer(s.path, s.build) for s in config.datasets]
    embodiments = []
    for spec, b in zip(config.datasets, buffers):
        if b.embodiment not in (HUMAN, ROBOT):
            raise DataError(f"{b.path}: embodiment {b.embodiment!r} is neither human nor robot")
        if spec.embodiment is not None and spec.embodiment != b.embodiment:
            raise DataError(f"{b.path} is a {b.embodiment} dataset, but the data config lists it as {spec.embodiment}")
        embodiments.append(b.embodiment)
    cameras = _check_compatible(buffers, embodiments, config.cameras)
    starts = []
    for spec, b in zip(config.datasets, buffers):
        if spec.episodes is not None and any(not 0 <= e < b.n_episodes for e in spec.episodes):
            raise DataError(f"{b.path}: episodes {spec.episodes} out of range (it has {b.n_episodes}: 0..{b.n_episodes - 1})")
        s = sample_starts(b.array("valid"), b.episode_ends, config.action_horizon, spec.episodes)
        if not len(s):
            raise DataError(f"{b.path} has no valid samples: {b.n_steps} steps, {int(b.array('valid').sum())} "
                            f"valid, none with a valid next step in its episode (record or select more episodes)")
        starts.append(s)
    return buffers, embodiments, starts, cameras


class CoTrainingLoader:
    """Batches as dicts of tensors (docs/TRAINING.md, "Data"). Training: endless, resumable through
    `state_dict()` / `load_state_dict()` (which count the batches handed out, not those prefetched)."""

    def __init__(self, config: DataConfig, dataset: CoTrainingDataset, sampler: CoTrainingSampler | None) -> None:
        self.config, self.dataset, self.sampler = config, dataset, sampler
        self.consumed = 0
        workers = config.num_workers
        pin = torch.cuda.is_available() if config.pin_memory is None else config.pin_memory
        common: dict[str, Any] = {
            "num_workers": workers, "pin_memory": pin, "worker_init_fn": _worker_init if workers else None,
            "persistent_workers": workers > 0, "prefetch_factor": config.prefetch_factor if workers else None,
            "multiprocessing_context": _context(config.multiprocessing_context) if workers else None}
        if sampler is not None:
            self.loader = DataLoader(dataset, batch_sampler=sampler, **common)
        else:
            self.loader = DataLoader(dataset, batch_size=config.batch_size, shuffle=False, drop_last=False, **common)

    # -- what the policy needs to know -----------------------------------------------------------
    @property
    def normalizers(self) -> list[Normalizer]:
        return self.dataset.normalizers

    @property
    def robot_normalizer(self) -> Normalizer | None:
        """The first robot dataset's (inference undoes it); None when training on human data only."""
        for e, n in zip(self.dataset.embodiments, self.dataset.normalizers):
            if e == ROBOT:
                return n
        return None

    @property
    def cameras(self) -> list[str]:
        return self.dataset.cameras

    @property
    def action_dim(self) -> int:
        return self.dataset.buffers[0].action_dim

    @property
    def state_dim(self) -> int:
        return self.dataset.buffers[0].state_dim

    def __len__(self) -> int:
        if self.sampler is not None:
            raise TypeError("the training stream is endless; count steps, not batches")
        return len(self.loader)

    # -- batches ---------------------------------------------------------------------------------
    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        if self.sampler is not None:
            self.sampler.position = self.consumed  # prefetched batches of an earlier pass are dropped
        for batch in self.loader:
            if self.sampler is not None:
                self.consumed += 1
            if not self.config.uint8_images:
                batch["images"] = batch["images"].float().div_(255.0)
            yield batch

    def state_dict(self) -> dict[str, Any]:
        if self.sampler is None:
            raise TypeError("an evaluation pass has no state to resume")
        return {"sampler": self.sampler.state_dict(position=self.consumed)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self.sampler is None:
            raise TypeError("an evaluation pass has no state to resume")
        if not isinstance(state, dict) or "sampler" not in state:
            raise DataError("loader state malformed (need its 'sampler' entry)")
        self.sampler.load_state_dict(state["sampler"])
        self.consumed = self.sampler.position


def make_loader(config: DataConfig, *, train: bool = True, normalizers: list[Normalizer] | None = None,
                rank: int = 0) -> CoTrainingLoader:
    """The loader of `config`'s datasets. `normalizers`: one per dataset (e.g. from a checkpoint or
    the training loader, for validation); None: fitted here over each dataset's valid samples.
    `rank`: the DDP rank (its own sample stream; `batch_size` is per rank)."""
    buffers, embodiments, starts, cameras = open_datasets(config)
    if normalizers is None:
        normalizers = [fit_normalizer(b, s, config.action_horizon, config.proprio_horizon) for b, s in zip(buffers, starts)]
    elif len(normalizers) != len(buffers):
        raise DataError(f"{len(normalizers)} normalizers given for {len(buffers)} datasets (one per dataset, in order)")
    for b, n in zip(buffers, normalizers):
        if n.dim("action") != b.action_dim or n.dim("state") != b.state_dim:
            raise DataError(f"normalizer for {b.path} is {n.dim('action')}-D action / {n.dim('state')}-D state, "
                            f"the dataset {b.action_dim} / {b.state_dim}")
    dataset = CoTrainingDataset(buffers, embodiments, starts, normalizers, config, cameras)
    sampler = CoTrainingSampler(starts, embodiments, [s.weight for s in config.datasets], config.batch_size,
                                config.seed, rank) if train else None
    return CoTrainingLoader(config, dataset, sampler)
