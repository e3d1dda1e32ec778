"""Policy settings. Defaults are the paper's sizes (docs/TRAINING.md "Policies"); `tiny()` presets run on a CPU.

The dataclasses load from YAML through yamlconfig (their `validate()` raises ConfigValueError naming
the field) and from plain dicts through `config_from_dict` (what a checkpoint stores), which refuses
unknown keys and wrong types with one line, like the YAML loader.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from yamlconfig import ConfigValueError

T = TypeVar("T")

# ImageNet statistics (torchvision / timm IMAGENET_DEFAULT_MEAN, _STD). Note: timm's augreg ViT weights
# were trained with mean = std = 0.5 instead; set `mean`/`std` to match the checkpoint you load.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class PolicyConfigError(ValueError):
    """A policy config or its shapes are unusable; str() is one line naming the field."""


@dataclass(kw_only=True)
class EncoderConfig:
    """The image encoder: one timm ViT shared by every palm camera, plus a linear state projection."""

    model: str = "vit_base_patch16_224"  # a timm model name, always built with pretrained=False
    image_size: int = 224  # images must arrive at this size (the data's `image_size`)
    # A local timm-compatible state dict (.pth/.pt/.bin/.safetensors) for the ViT; None: random init.
    # Nothing is ever downloaded.
    weights: Path | None = None
    # Size overrides passed to timm's VisionTransformer (None keeps the named model's own); the tiny preset
    # uses them.
    patch_size: int | None = None
    embed_dim: int | None = None
    depth: int | None = None
    num_heads: int | None = None
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    state_embed_dim: int = 128  # width of the state projection (diffusion's condition; ACT uses its dim)

    @classmethod
    def tiny(cls) -> EncoderConfig:
        return cls(model="vit_tiny_patch16_224", image_size=224, patch_size=16, embed_dim=64, depth=2,
                   num_heads=2, state_embed_dim=32)

    def validate(self) -> None:
        _positive(self, "image_size", "state_embed_dim", "patch_size", "embed_dim", "depth", "num_heads")
        if self.patch_size is not None and self.image_size % self.patch_size:
            raise ConfigValueError("image_size", f"{self.image_size} is not a multiple of patch_size "
                                                 f"{self.patch_size}")
        if self.embed_dim is not None and self.num_heads is not None and self.embed_dim % self.num_heads:
            raise ConfigValueError("num_heads", f"embed_dim {self.embed_dim} is not divisible by {self.num_heads}")
        if any(s <= 0 for s in self.std):
            raise ConfigValueError("std", "every channel's std must be > 0")


@dataclass(kw_only=True)
class DiffusionConfig:
    """1-D conditional U-Net (FiLM) and its DDPM/DDIM schedule, as in Diffusion Policy (Chi et al. 2023)."""

    down_dims: list[int] = field(default_factory=lambda: [256, 512, 1024])
    kernel_size: int = 3
    n_groups: int = 8  # GroupNorm groups
    dropout: float = 0.1
    diffusion_step_embed_dim: int = 256  # Diffusion Policy's default
    train_steps: int = 100  # DDPM timesteps in training
    eval_steps: int = 16  # DDIM steps at inference
    prediction: Literal["epsilon", "sample"] = "epsilon"
    beta_schedule: Literal["squaredcos_cap_v2", "linear", "scaled_linear"] = "squaredcos_cap_v2"
    clip_sample: bool = True  # actions are normalized to [-1, 1]

    @classmethod
    def tiny(cls) -> DiffusionConfig:
        return cls(down_dims=[64, 128, 256], diffusion_step_embed_dim=32)

    def validate(self) -> None:
        if not self.down_dims or any(d <= 0 for d in self.down_dims):
            raise ConfigValueError("down_dims", "must be a non-empty list of positive channel counts")
        _positive(self, "kernel_size", "n_groups", "diffusion_step_embed_dim", "train_steps", "eval_steps")
        if self.kernel_size % 2 == 0:
            raise ConfigValueError("kernel_size", f"{self.kernel_size} must be odd (same-length convolutions)")
        bad = [d for d in self.down_dims if d % self.n_groups]
        if bad:
            raise ConfigValueError("n_groups", f"GroupNorm needs every down_dims entry divisible by {self.n_groups}; "
                                               f"{bad[0]} is not")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigValueError("dropout", f"{self.dropout} must be in [0, 1)")
        if self.eval_steps > self.train_steps:
            raise ConfigValueError("eval_steps", f"{self.eval_steps} exceeds train_steps {self.train_steps}")


@dataclass(kw_only=True)
class ActConfig:
    """Action Chunking with Transformers (Zhao et al. 2023): CVAE + transformer encoder-decoder."""

    dim: int = 768
    heads: int = 8
    enc_layers: int = 4
    dec_layers: int = 6
    cvae_layers: int = 4  # ACT's CVAE encoder has as many layers as its transformer encoder
    ff_dim: int = 3200
    dropout: float = 0.1
    latent_dim: int = 32
    kl_weight: float = 10.0
    # "patches": every ViT token of every camera enters the encoder (ACT feeds its whole ResNet feature map);
    # "cls": one pooled token per camera (cheaper).
    image_tokens: Literal["patches", "cls"] = "patches"

    @classmethod
    def tiny(cls) -> ActConfig:
        return cls(dim=64, heads=4, enc_layers=2, dec_layers=2, cvae_layers=2, ff_dim=128, latent_dim=8)

    def validate(self) -> None:
        _positive(self, "dim", "heads", "enc_layers", "dec_layers", "cvae_layers", "ff_dim", "latent_dim")
        if self.dim % self.heads:
            raise ConfigValueError("heads", f"dim {self.dim} is not divisible by {self.heads} heads")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigValueError("dropout", f"{self.dropout} must be in [0, 1)")
        if self.kl_weight < 0:
            raise ConfigValueError("kl_weight", f"{self.kl_weight} must be >= 0")


@dataclass(kw_only=True)
class PolicyConfig:
    """Which policy, its action horizon, and the settings of its parts (only the chosen kind's are used)."""

    kind: Literal["diffusion", "act"] = "diffusion"
    horizon: int = 48  # Ta: action chunk length (paper: 48)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    act: ActConfig = field(default_factory=ActConfig)

    @classmethod
    def tiny(cls, kind: Literal["diffusion", "act"] = "diffusion", horizon: int = 48) -> PolicyConfig:
        return cls(kind=kind, horizon=horizon, encoder=EncoderConfig.tiny(), diffusion=DiffusionConfig.tiny(),
                   act=ActConfig.tiny())

    def validate(self) -> None:
        _positive(self, "horizon")
        for name in ("encoder", "diffusion", "act"):
            try:
                getattr(self, name).validate()
            except ConfigValueError as e:
                raise ConfigValueError(f"{name}.{e.field}", e.message) from None


@dataclass(kw_only=True)
class PolicyShapes:
    """What the datasets decide (not the config): widths, the state's rows and the cameras, in order."""

    action_dim: int  # 9+J per hand: 26 one hand (LEAP V2), 52 bimanual
    state_dim: int  # width of one state row (the dataset's data/state width)
    cameras: tuple[str, ...]  # the dataset's `cameras` order
    state_steps: int = 1  # To: rows of state per sample (data/state already holds the H-step history)

    def validate(self) -> None:
        _positive(self, "action_dim", "state_dim", "state_steps")
        if not self.cameras:
            raise ConfigValueError("cameras", "at least one palm camera is needed")


def _positive(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if value is not None and value <= 0:
            raise ConfigValueError(name, f"{value} must be > 0")


def config_from_dict(cls: type[T], data: Mapping[str, Any] | T, where: str = "") -> T:
    """Build dataclass `cls` from a (nested) dict, strictly; already-built instances pass through.

    Raises PolicyConfigError (one line: `field: problem`) for unknown keys, wrong types or failed checks."""
    obj = data if isinstance(data, cls) else _convert(cls, data, where)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        try:
            validate()
        except ConfigValueError as e:
            raise PolicyConfigError(f"{where}{e.field}: {e.message}") from None
    return typing.cast(T, obj)


def config_to_dict(obj: Any) -> dict[str, Any]:
    """A config as plain JSON-able data (paths as strings, tuples as lists), for checkpoints."""
    def plain(v: Any) -> Any:
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v
    return plain(dataclasses.asdict(obj))


def _convert(tp: Any, value: Any, where: str) -> Any:
    name = where.rstrip(".") or "config"
    origin = typing.get_origin(tp)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise PolicyConfigError(f"{name}: expected a mapping, got {type(value).__name__}")
        hints = typing.get_type_hints(tp)
        fields = {f.name: f for f in dataclasses.fields(tp)}
        unknown = sorted(set(value) - set(fields))
        if unknown:
            raise PolicyConfigError(f"{where}{unknown[0]}: unknown setting (known: {', '.join(fields)})")
        kwargs = {k: _convert(hints[k], v, f"{where}{k}.") for k, v in value.items()}
        try:
            return tp(**kwargs)
        except TypeError as e:  # a required field is missing
            raise PolicyConfigError(f"{name}: {e}") from None
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(inner, value, where)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise PolicyConfigError(f"{name}: {value!r} is not one of {list(typing.get_args(tp))}")
        return value
    if origin in (list, tuple):
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise PolicyConfigError(f"{name}: expected a list, got {type(value).__name__}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise PolicyConfigError(f"{name}: expected {len(args)} values, got {len(value)}")
            return tuple(_convert(a, v, f"{where}") for a, v in zip(args, value))
        out = [_convert(args[0], v, where) for v in value]
        return tuple(out) if origin is tuple else out
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise PolicyConfigError(f"{name}: expected a path, got {type(value).__name__}")
        return Path(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise PolicyConfigError(f"{name}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise PolicyConfigError(f"{name}: expected a number, got {value!r}")
        return float(value)
    if tp in (str, bool):
        if not isinstance(value, tp):
            raise PolicyConfigError(f"{name}: expected {tp.__name__}, got {value!r}")
        return value
    raise PolicyConfigError(f"{name}: unsupported setting type {tp}")  # a bug in this file, not the user's
