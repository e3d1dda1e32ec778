"""A trained policy for the robot: `PolicyRunner.load(checkpoint)` then `predict(observation) -> ActionChunk`.

The checkpoint rebuilds everything (trainer/train/checkpoint.py): the policy from its spec, its weights
(the EMA ones by default, as validation uses), the robot dataset's normalizer (the one inference
undoes; a human-only policy has none and uses its first dataset's) and the image view from the
training config's augmentation. The hands, their joint count and the step rate are the training
datasets' (the checkpoint's `layout`); the state history follows from the policy's widths
(docs/FORMAT.md). A checkpoint without `layout` gets all from the widths, preferring the LEAP hands'
16 / 17 joints where two would fit, and 30 Hz.
"""
from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from contract.manifest import sha256_file
from trainer.data import DataError, Normalizer
from trainer.data.augment import AugmentConfig
from trainer.infer.chunk import ActionChunk, Observation, absolute_targets
from trainer.infer.prepare import (DATASET_IMAGE_SIZE, MAX_SIDE, Layout, check_poses, check_timestamp, images_input,
                                   layouts, state_input)
from trainer.policy import EncoderWeightsError, Policy, PolicyConfigError, build_policy
from trainer.train.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint

LEAP_JOINTS = (17, 16)  # LEAP V2, v1: the layout preferred when the widths fit two


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint file, or a training `out` folder (its latest checkpoint)."""
    path = Path(path)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise CheckpointError(f"{path}: a folder without checkpoints (give a step-*.pt file or a training out folder)")
        return found
    return path


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise CheckpointError(f"device {name}: CUDA is not available on this machine (use --device cpu)")
    try:
        return torch.device(name)
    except RuntimeError:
        raise CheckpointError(f"device {name!r}: not a torch device (cpu, cuda, cuda:N or auto)") from None


def _layout(ckpt: dict[str, Any], saved: dict[str, Any], policy: Policy, path: Path, sides: int | None) -> Layout:
    """`saved`: the checkpoint's `layout` ({} when it has none)."""
    s = policy.shapes
    if sides is None and isinstance(saved.get("sides"), list):
        sides = len(saved["sides"])  # written by `dexwild train` since the checkpoint carries it
    fits = [f for f in layouts(s.action_dim, s.state_dim) if sides is None or f[0] == sides]
    if isinstance(saved.get("joint_names"), list):
        fits = [f for f in fits if f[1] == len(saved["joint_names"])] or fits
    if not fits:
        raise CheckpointError(f"checkpoint {path}: action width {s.action_dim} and state width {s.state_dim} fit no "
                              f"hand layout{'' if sides is None else f' with {sides} hand(s)'} (docs/FORMAT.md)")
    fits.sort(key=lambda f: (f[1] not in LEAP_JOINTS, f[0]))
    n_sides, joints, history = fits[0]
    aug = ((ckpt.get("config") or {}).get("data") or {}).get("augmentation") or {}
    crop = float(aug.get("crop_ratio", AugmentConfig.crop_ratio)) if aug.get("enabled", True) else 1.0
    stored = saved.get("image_size")  # checkpoints written before it was saved: the default size
    if stored is not None and (not isinstance(stored, int) or not 16 <= stored <= MAX_SIDE):
        raise CheckpointError(f"checkpoint {path}: layout image_size {stored!r} is not a side in pixels")
    return Layout(sides=n_sides, joints=joints, history=history, state_steps=s.state_steps,
                  cameras=tuple(s.cameras), image_size=policy.config.encoder.image_size, crop_ratio=crop,
                  dataset_image_size=stored or DATASET_IMAGE_SIZE)


DEFAULT_HZ = 30.0  # a checkpoint that does not say its datasets' policy_hz


class PolicyRunner:
    """One loaded policy; `predict` is safe to call from several threads (one at a time inside)."""

    def __init__(self, policy: Policy, normalizer: Normalizer, layout: Layout, model_id: str, step: int,
                 device: torch.device, hz: float = DEFAULT_HZ, seed: int = 0) -> None:
        self.policy, self.normalizer, self.layout = policy.eval(), normalizer, layout
        self.model_id, self.step, self.device, self.hz = model_id, step, device, hz
        self.generator = torch.Generator(device=device).manual_seed(seed)  # repeatable diffusion noise
        self._lock = threading.Lock()

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", use_ema: bool = True, hz: float | None = None,
             sides: int | None = None, seed: int = 0) -> PolicyRunner:
        """The policy of a checkpoint file (or a training out folder's latest); CheckpointError (one line)
        for a missing, unreadable or foreign file, or one whose contents do not make a policy."""
        path = resolve_checkpoint(path)
        dev = _device(device)
        ckpt = load_checkpoint(path)
        try:
            spec = ckpt["policy"]
            policy = build_policy(spec["config"], spec["shapes"], load_weights=False)
            weights = ckpt.get("ema") if use_ema and ckpt.get("ema") is not None else ckpt["model"]
            policy.load_state_dict(weights)
            norms = [Normalizer.from_dict(n) for n in ckpt["normalizers"]]
            robot = ckpt.get("robot_normalizer")
            normalizer = norms[robot if robot is not None else 0]
        except (KeyError, TypeError, IndexError, RuntimeError, DataError, PolicyConfigError,
                EncoderWeightsError) as e:
            first = (str(e).strip().splitlines() or [type(e).__name__])[0][:160]
            raise CheckpointError(f"checkpoint {path} does not make a policy ({type(e).__name__}: {first}); "
                                  f"give a checkpoint written by `dexwild train`") from None
        if normalizer.dim("action") != policy.shapes.action_dim or normalizer.dim("state") != policy.shapes.state_dim:
            raise CheckpointError(f"checkpoint {path}: its normalizer does not fit its policy (a damaged checkpoint)")
        saved = ckpt.get("layout") if isinstance(ckpt.get("layout"), dict) else {}
        layout = _layout(ckpt, saved, policy, path, sides)
        if hz is None:  # the datasets' policy_hz, as the checkpoint carries it
            hz = float(saved.get("policy_hz") or DEFAULT_HZ)
        step = int(ckpt["step"])
        model_id = f"{policy.kind}-{sha256_file(path)[:12]}-step{step}"
        return cls(policy.to(dev), normalizer, layout, model_id, step, dev, hz, seed)

    def info(self) -> dict[str, Any]:
        """The policy's contract with the robot (what `predict` takes and returns), as plain data."""
        lay, shp = self.layout, self.policy.shapes
        return {"model_id": self.model_id, "kind": self.policy.kind, "step": self.step, "cameras": list(lay.cameras),
                "sides": lay.sides, "joints": lay.joints, "history": lay.history, "state_steps": lay.state_steps,
                "poses_needed": lay.poses_needed, "image_size": lay.image_size, "horizon": self.policy.config.horizon,
                "action_dim": shp.action_dim, "state_dim": shp.state_dim, "hz": self.hz,
                "normalizer": self.normalizer.name, "device": str(self.device)}

    def inputs(self, obs: Observation) -> tuple[dict[str, torch.Tensor], np.ndarray, float]:
        """The policy's batch of one (normalized state), the checked poses and timestamp; ObservationError."""
        t = check_timestamp(obs.timestamp)
        poses = check_poses(obs.ee_pose, self.layout)
        images = images_input(obs, self.layout)
        state = self.normalizer.normalize("state", state_input(poses, self.layout))
        batch = {"images": torch.from_numpy(images).unsqueeze(0).to(self.device),
                 "state": torch.from_numpy(np.asarray(state, np.float32)).unsqueeze(0).to(self.device)}
        return batch, poses, t

    def predict(self, obs: Observation) -> ActionChunk:
        """The chunk for `obs` in robot units; ObservationError (one line, naming the field) for bad input."""
        start = time.perf_counter()
        batch, poses, t = self.inputs(obs)
        with self._lock, torch.inference_mode():
            normalized = self.policy.predict_action(batch, generator=self.generator)[0].float().cpu().numpy()
        relative = np.asarray(self.normalizer.unnormalize("action", normalized.astype(np.float64)))
        ee_pose, joints = absolute_targets(relative, poses[-1], self.layout.sides)
        steps = np.arange(1, len(relative) + 1)
        return ActionChunk(timestamp=t, timestamps=t + steps / self.hz, ee_pose=ee_pose, hand_joints=joints,
                           relative=relative, model_id=self.model_id, inference_s=time.perf_counter() - start,
                           ensembled=np.ones(len(relative), np.int64))
