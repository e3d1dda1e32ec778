"""Observations in: the batch checks, the shared ViT image encoder with its state projection, the Policy base.

One set of ViT weights serves every palm camera (cameras are folded into the batch), so adding a camera
adds features, not parameters. Weights come from a local file only: the model is always built with
pretrained=False, so nothing is downloaded (no timm / Hugging Face hub access).
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import timm
import torch
from torch import Tensor, nn

from trainer.policy.config import (EncoderConfig, PolicyConfig, PolicyConfigError, PolicyShapes,
                                   config_to_dict)


class EncoderWeightsError(ValueError):
    """An encoder weights file is missing, unreadable or does not fit the model; str() is one line."""


class BatchError(ValueError):
    """A batch does not have the shapes the policy was built for; str() is one line."""


def build_vit(cfg: EncoderConfig) -> nn.Module:
    """The timm model of `cfg`, random weights, no classifier (num_classes=0: forward gives features)."""
    overrides = {k: getattr(cfg, k) for k in ("patch_size", "embed_dim", "depth", "num_heads")
                 if getattr(cfg, k) is not None}
    try:
        # pretrained=False is what keeps timm off the network; weights come only from load_vit_weights.
        return timm.create_model(cfg.model, pretrained=False, num_classes=0, img_size=cfg.image_size, **overrides)
    except (RuntimeError, TypeError, ValueError, AssertionError) as e:
        raise PolicyConfigError(f"encoder.model: cannot build timm model {cfg.model!r} at image_size "
                                f"{cfg.image_size} with {overrides or 'its own sizes'}: {_first_line(e)}") from None


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """The tensors of a local weights file: a state dict, or a checkpoint holding one under 'state_dict'/'model'."""
    path = Path(path)
    if not path.is_file():
        raise EncoderWeightsError(f"encoder weights {path}: no such file (set encoder.weights to a local timm "
                                  f"state dict, or to null for random initialisation; nothing is downloaded)")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file
            data: Any = load_file(str(path))
        else:
            data = torch.load(path, map_location="cpu", weights_only=True)  # no pickled code runs
    except Exception as e:  # noqa: BLE001 - any reader failure means the same thing to the user
        raise EncoderWeightsError(f"encoder weights {path}: not a readable weights file "
                                  f"({type(e).__name__}: {_first_line(e)})") from None
    while isinstance(data, Mapping) and any(isinstance(data.get(k), Mapping) for k in ("state_dict", "model")):
        data = next(data[k] for k in ("state_dict", "model") if isinstance(data.get(k), Mapping))
    if not isinstance(data, Mapping) or not data or not all(isinstance(v, Tensor) for v in data.values()):
        raise EncoderWeightsError(f"encoder weights {path}: holds no state dict (expected a dict of tensors, or a "
                                  f"checkpoint with one under 'state_dict' or 'model')")
    out = {str(k): v for k, v in data.items()}
    if all(k.startswith("module.") for k in out):  # saved from a DDP-wrapped model
        out = {k[len("module."):]: v for k, v in out.items()}
    return out


def load_vit_weights(model: nn.Module, path: str | Path) -> None:
    """Load a timm-compatible state dict into `model`, strictly; on any mismatch nothing is loaded."""
    state = read_state_dict(path)
    if isinstance(model.get_classifier(), nn.Identity):  # our model has no classifier: a checkpoint's is unused
        state = {k: v for k, v in state.items() if not k.startswith("head.")}
    from timm.models.vision_transformer import VisionTransformer, checkpoint_filter_fn
    if isinstance(model, VisionTransformer):  # timm's own conversions: resized position / patch embeddings
        state = checkpoint_filter_fn(state, model)
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    wrong = [f"{k} {tuple(state[k].shape)} vs {tuple(v.shape)}" for k, v in own.items()
             if k in state and state[k].shape != v.shape]
    if missing or unexpected or wrong:
        parts = [f"{len(x)} {what} (first: {', '.join(x[:3])})"
                 for x, what in ((missing, "missing"), (unexpected, "unexpected"), (wrong, "of the wrong shape"))
                 if x]
        raise EncoderWeightsError(f"encoder weights {path} do not fit the encoder model: keys {'; '.join(parts)} "
                                  f"(is encoder.model / its sizes the model the file was saved from?)")
    model.load_state_dict(state, strict=True)


class ObsEncoder(nn.Module):
    """Palm images (B, C, 3, H, W), float in [0, 1] or uint8, and state (B, To, S) -> features.

    `forward` gives the global condition of the diffusion U-Net: each camera's pooled ViT feature (CLS token),
    concatenated in camera order, then the linear projection of the flattened state. `image_tokens` gives
    every ViT token per camera, for ACT."""

    def __init__(self, cfg: EncoderConfig, shapes: PolicyShapes, state_out_dim: int, load_weights: bool = True):
        super().__init__()
        self.cfg = cfg
        self.n_cameras = len(shapes.cameras)
        self.vit = build_vit(cfg)
        if cfg.weights is not None and load_weights:
            load_vit_weights(self.vit, cfg.weights)
        # Normalisation is part of the model so data and inference can never disagree about it.
        self.register_buffer("mean", torch.tensor(cfg.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(cfg.std).view(1, 3, 1, 1), persistent=False)
        self.feature_dim = int(self.vit.num_features)
        self.state_proj = nn.Linear(shapes.state_steps * shapes.state_dim, state_out_dim)
        self.out_dim = self.n_cameras * self.feature_dim + state_out_dim
        with torch.no_grad():  # the token count of one camera (prefix + patches), for ACT's position embeddings
            probe = self.vit.forward_features(torch.zeros(1, 3, cfg.image_size, cfg.image_size))
        self.tokens_per_camera = int(probe.shape[1])

    def _tokens(self, images: Tensor) -> Tensor:
        x = images.flatten(0, 1)  # cameras folded into the batch: shared weights
        if x.dtype == torch.uint8:  # the loader's `uint8_images`: scaled here, on the model's device
            x = x.to(self.mean.dtype) / 255.0
        x = (x - self.mean) / self.std
        return self.vit.forward_features(x)  # (B*C, N, D)

    def image_tokens(self, images: Tensor) -> Tensor:
        """(B, C, N, D): every token (prefix + patches) of every camera."""
        tokens = self._tokens(images)
        return tokens.reshape(images.shape[0], images.shape[1], *tokens.shape[1:])

    def image_features(self, images: Tensor) -> Tensor:
        """(B, C, D): each camera's pooled feature (timm's head without classifier: the CLS token)."""
        pooled = self.vit.forward_head(self._tokens(images), pre_logits=True)
        return pooled.reshape(images.shape[0], images.shape[1], -1)

    def state_features(self, state: Tensor) -> Tensor:
        return self.state_proj(state.flatten(1))

    def forward(self, images: Tensor, state: Tensor) -> Tensor:
        return torch.cat([self.image_features(images).flatten(1), self.state_features(state)], dim=1)


class Policy(nn.Module):
    """What the training loop and the server see: compute_loss(batch) and predict_action(obs).

    Batches follow docs/TRAINING.md: images (B, C, 3, H, W) in [0, 1], state (B, To, S), action (B, Ta, A) and
    action_mask (B, Ta) normalized; `embodiment` and `dataset` may be present and are not used (per-dataset
    normalization is what tells human and robot data apart)."""

    kind = "policy"

    def __init__(self, config: PolicyConfig, shapes: PolicyShapes):
        super().__init__()
        self.config = config
        self.shapes = shapes

    def spec(self) -> dict[str, Any]:
        """Everything build_policy needs to rebuild this model (weights aside): goes into checkpoints."""
        return {"config": config_to_dict(self.config), "shapes": config_to_dict(self.shapes)}

    def compute_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        raise NotImplementedError

    def predict_action(self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        raise NotImplementedError

    def check_batch(self, batch: Mapping[str, Any], with_action: bool) -> tuple[Tensor, Tensor]:
        """(images, state) after checking every tensor the policy reads; BatchError says what is wrong."""
        size, cams = self.config.encoder.image_size, len(self.shapes.cameras)
        keys = ("images", "state") + (("action", "action_mask") if with_action else ())
        absent = [k for k in keys if not isinstance(batch.get(k), Tensor)]
        if absent:
            raise BatchError(f"batch lacks tensor {absent[0]!r} (a batch holds {', '.join(keys)})")
        expect = {"images": (cams, 3, size, size), "state": (self.shapes.state_steps, self.shapes.state_dim)}
        if with_action:
            expect |= {"action": (self.config.horizon, self.shapes.action_dim), "action_mask": (self.config.horizon,)}
        b = batch["images"].shape[0]
        for k, shape in expect.items():
            got = tuple(batch[k].shape)
            if got != (b, *shape):
                raise BatchError(f"batch[{k!r}] has shape {got}, expected {('B', *shape)} (policy built for cameras "
                                 f"{list(self.shapes.cameras)}, image_size {size}, state {self.shapes.state_steps}x"
                                 f"{self.shapes.state_dim}, horizon {self.config.horizon}, action_dim "
                                 f"{self.shapes.action_dim})")
        if not (batch["images"].is_floating_point() or batch["images"].dtype == torch.uint8):
            raise BatchError(f"batch['images'] is {batch['images'].dtype}, expected float in [0, 1] or uint8 0..255")
        if with_action and batch["action_mask"].dtype != torch.bool:
            raise BatchError(f"batch['action_mask'] is {batch['action_mask'].dtype}, expected torch.bool")
        return batch["images"], batch["state"]


def fill_padding(action: Tensor, mask: Tensor) -> Tensor:
    """Each padded step (mask False) replaced by the last real step before it (zeros before any real one).

    The interface already pads that way; doing it here makes the loss provably independent of whatever a
    padded target holds (the U-Net's convolutions and ACT's CVAE would otherwise see it)."""
    steps = torch.arange(mask.shape[1], device=mask.device).expand_as(mask)
    last = torch.where(mask, steps, -1).cummax(dim=1).values
    filled = action.gather(1, last.clamp(min=0).unsqueeze(-1).expand_as(action))
    filled = torch.where((last >= 0).unsqueeze(-1), filled, torch.zeros_like(action))
    return torch.where(mask.unsqueeze(-1), action, filled)


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of (B, Ta, A) `values` over the real steps only."""
    weights = mask.unsqueeze(-1).to(values.dtype)
    return (values * weights).sum() / (weights.sum() * values.shape[-1]).clamp(min=1.0)


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__
