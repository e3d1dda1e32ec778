"""Policies (trainer/policy): shapes, the paper-size models, overfitting, masking, encoder weights, no network.

Batches are made here as trainer.data delivers them (docs/TRAINING.md): images (B, C, 3, H, W) in [0, 1],
state (B, To, S), action (B, Ta, A) and action_mask (B, Ta), normalized.
"""
from __future__ import annotations

import dataclasses
import json
import math
import socket
from pathlib import Path

import pytest
import timm
import torch

from trainer.policy import (BatchError, EncoderConfig, EncoderWeightsError, PolicyConfig, PolicyConfigError,
                            build_policy, build_vit)

ONE_HAND = dict(action_dim=26, state_dim=3, cameras=("right_palm_thumb", "right_palm_pinky"))
# Bimanual: 52-D actions; state = 2 hands x 3 x H=3 positions + the 9-D inter-hand pose (docs/FORMAT.md).
TWO_HANDS = dict(action_dim=52, state_dim=27, cameras=("left_palm_thumb", "left_palm_pinky", "right_palm_thumb",
                                                       "right_palm_pinky"))
SMALL = 64  # image size of the CPU tests: 16 patches per camera for the tiny ViT


@pytest.fixture
def one_thread():
    """The tiny models are dominated by per-operation overhead: one thread is fastest and unaffected by load."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny(kind: str, horizon: int = 48, size: int = SMALL, dropout: float | None = None) -> PolicyConfig:
    cfg = PolicyConfig.tiny(kind, horizon=horizon)
    cfg.encoder.image_size = size
    if dropout is not None:
        cfg.diffusion.dropout = cfg.act.dropout = dropout
    return cfg


def make_batch(shapes: dict, b: int, horizon: int = 48, size: int = SMALL, steps: int = 1, seed: int = 0) -> dict:
    """Distinct samples: smooth chunks in [-1, 1], per-sample image colours and states, the last sample padded."""
    g = torch.Generator().manual_seed(seed)
    a, s, c = shapes["action_dim"], shapes["state_dim"], len(shapes["cameras"])
    t = torch.linspace(0, 1, horizon)
    action = torch.tanh(0.5 * torch.randn(b, 1, a, generator=g) + 1.5 * torch.randn(b, 1, a, generator=g) * t[:, None])
    mask = torch.ones(b, horizon, dtype=torch.bool)
    mask[-1, horizon * 2 // 3:] = False  # an episode end: padding repeats the last real action
    action[-1, horizon * 2 // 3:] = action[-1, horizon * 2 // 3 - 1]
    colour = torch.linspace(0.15, 0.85, b).view(b, 1, 1, 1, 1)
    images = (colour + 0.1 * torch.rand(b, c, 3, size, size, generator=g)).clamp(0, 1)
    return {"images": images, "state": torch.randn(b, steps, s, generator=g), "action": action, "action_mask": mask,
            "embodiment": torch.zeros(b, dtype=torch.long), "dataset": torch.zeros(b, dtype=torch.long)}


def obs_of(batch: dict) -> dict:
    return {k: v for k, v in batch.items() if k not in ("action", "action_mask")}


def mean_abs_error(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> float:
    return float(((pred - target).abs() * mask[..., None]).sum() / (mask.sum() * target.shape[-1]))


# --- shapes -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["diffusion", "act"])
@pytest.mark.parametrize("hands,steps", [(ONE_HAND, 1), (TWO_HANDS, 1), (TWO_HANDS, 3)], ids=["one", "two", "two-To3"])
def test_loss_and_chunks_have_the_shapes_of_one_and_two_hands(kind, hands, steps, one_thread):
    policy = build_policy(tiny(kind), dict(hands, state_steps=steps))
    batch = make_batch(hands, 3, steps=steps)
    loss, info = policy.compute_loss(batch)
    assert loss.shape == () and math.isfinite(loss.item()) and info["loss"] == pytest.approx(loss.item())
    loss.backward()
    # Every part is on the path of the loss: the shared ViT, the state projection, the action head.
    assert all(p.grad is not None for p in policy.parameters())
    policy.eval()
    chunk = policy.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (3, 48, hands["action_dim"]) and torch.isfinite(chunk).all()


def test_diffusion_takes_any_horizon(one_thread):
    policy = build_policy(tiny("diffusion", horizon=10), ONE_HAND).eval()  # 10 is not a multiple of 4
    chunk = policy.predict_action(obs_of(make_batch(ONE_HAND, 2, horizon=10)))
    assert chunk.shape == (2, 10, 26)


def test_uint8_images_are_scaled_by_the_encoder():
    policy = build_policy(tiny("act"), ONE_HAND).eval()
    obs = obs_of(make_batch(ONE_HAND, 2))
    as_bytes = (obs["images"] * 255).round().to(torch.uint8)  # what the loader's `uint8_images: true` delivers
    expected = policy.predict_action({**obs, "images": as_bytes.float() / 255})
    assert torch.allclose(policy.predict_action({**obs, "images": as_bytes}), expected, atol=1e-5)
    with pytest.raises(BatchError, match="expected float in \\[0, 1\\] or uint8"):
        policy.predict_action({**obs, "images": as_bytes.to(torch.int32)})


def test_cameras_share_one_encoder():
    one = build_policy(tiny("diffusion"), dict(ONE_HAND, cameras=("right_palm_thumb",)))
    two = build_policy(tiny("diffusion"), ONE_HAND)
    vit = sum(p.numel() for p in one.encoder.vit.parameters())
    assert vit == sum(p.numel() for p in two.encoder.vit.parameters())
    assert two.encoder.out_dim - one.encoder.out_dim == one.encoder.feature_dim  # one more feature block, no weights


def test_a_batch_of_the_wrong_shape_is_one_clear_line():
    policy = build_policy(tiny("act"), ONE_HAND)
    good = make_batch(ONE_HAND, 2)
    cases = {"images": make_batch(TWO_HANDS, 2)["images"], "state": torch.zeros(2, 1, 27),
             "action": torch.zeros(2, 47, 26), "action_mask": torch.ones(2, 48)}
    for key, value in cases.items():
        with pytest.raises(BatchError) as e:
            policy.compute_loss({**good, key: value})
        assert key in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(BatchError, match="image_size 64"):
        policy.predict_action(obs_of(make_batch(ONE_HAND, 2, size=32)))
    with pytest.raises(BatchError, match="lacks tensor 'state'"):
        policy.predict_action({"images": good["images"]})


# --- configs ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("config,message", [
    ({"diffusion": {"down_dim": [64]}}, "diffusion.down_dim: unknown setting"),
    ({"horizon": "48"}, "horizon: expected an integer"),
    ({"kind": "transformer"}, "kind: 'transformer' is not one of"),
    ({"diffusion": {"down_dims": [12, 24]}}, "diffusion.n_groups: GroupNorm needs"),
    ({"diffusion": {"eval_steps": 200}}, "diffusion.eval_steps: 200 exceeds train_steps 100"),
    ({"act": {"dim": 100}}, "act.heads: dim 100 is not divisible by 8"),
    ({"encoder": {"model": "no_such_vit"}}, "encoder.model: cannot build timm model 'no_such_vit'"),
])
def test_a_bad_setting_is_one_line_naming_it(config, message):
    with pytest.raises(PolicyConfigError) as e:
        build_policy(config, ONE_HAND)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_bad_shapes_are_one_line():
    with pytest.raises(PolicyConfigError, match="shapes.cameras: at least one palm camera"):
        build_policy(tiny("act"), dict(ONE_HAND, cameras=()))


@pytest.mark.parametrize("kind", ["diffusion", "act"])
def test_the_spec_rebuilds_the_same_model(kind, one_thread):
    policy = build_policy(tiny(kind), ONE_HAND).eval()
    spec = json.loads(json.dumps(policy.spec()))  # what a checkpoint stores: plain JSON
    again = build_policy(**spec, load_weights=False).eval()
    again.load_state_dict(policy.state_dict(), strict=True)
    obs = obs_of(make_batch(ONE_HAND, 2))
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(3))
    b = again.predict_action(obs, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and again.config == policy.config


def test_policy_config_loads_from_yaml(tmp_path):
    from yamlconfig import ConfigError, load_yaml_dataclass
    good = tmp_path / "policy.yaml"
    good.write_text("kind: act\nhorizon: 16\nact:\n  dim: 256\n  ff_dim: 1024\nencoder:\n  weights: /x/vit.pth\n")
    cfg = load_yaml_dataclass(PolicyConfig, good)
    assert (cfg.kind, cfg.horizon, cfg.act.dim, cfg.act.heads, cfg.encoder.weights) == ("act", 16, 256, 8,
                                                                                        Path("/x/vit.pth"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("kind: diffusion\ndiffusion:\n  kernel_size: 4\n")
    with pytest.raises(ConfigError, match=r"bad.yaml:\d+: diffusion.kernel_size: 4 must be odd"):
        load_yaml_dataclass(PolicyConfig, bad)


# --- the paper's sizes --------------------------------------------------------------------------------------
# Parameter counts derived layer by layer from the architectures (PyTorch's layer shapes), not read off a run.

def linear(i: int, o: int) -> int:
    return i * o + o


def conv(i: int, o: int, k: int) -> int:
    return i * o * k + o


def vit_params(d: int, depth: int, patch: int, size: int, mlp: int = 4) -> int:
    """timm VisionTransformer with a CLS token and no classifier: patch embedding, CLS, positions, blocks, norm."""
    block = 2 * (2 * d) + linear(d, 3 * d) + linear(d, d) + linear(d, mlp * d) + linear(mlp * d, d)
    return conv(3, d, patch * patch) + d + ((size // patch) ** 2 + 1) * d + depth * block + 2 * d


def unet_params(a: int, cond: int, dims: list[int], k: int, e: int) -> int:
    film = e + cond

    def block(i: int, o: int) -> int:  # two conv+GroupNorm blocks, the FiLM linear, the 1x1 residual
        return conv(i, o, k) + 2 * o + conv(o, o, k) + 2 * o + linear(film, 2 * o) + (conv(i, o, 1) if i != o else 0)

    n = linear(e, 4 * e) + linear(4 * e, e)  # diffusion step MLP
    c_in = a
    for i, c in enumerate(dims):
        n += block(c_in, c) + block(c, c) + (conv(c, c, 3) if i < len(dims) - 1 else 0)
        c_in = c
    n += 2 * block(dims[-1], dims[-1])
    for i in range(len(dims) - 1):
        n += conv(dims[i + 1], dims[i + 1], 4) + block(dims[i + 1] + dims[i], dims[i]) + block(dims[i], dims[i])
    return n + conv(dims[0], a, 1)


def act_params(a: int, s: int, cams: int, tokens: int, vit_dim: int, d: int, f: int, latent: int, ta: int,
               enc: int, dec: int, cvae: int) -> int:
    attention = 4 * d * d + 4 * d  # in_proj (3d x d + 3d) + out_proj
    ff = linear(d, f) + linear(f, d)
    enc_layer, dec_layer = attention + ff + 2 * (2 * d), 2 * attention + ff + 3 * (2 * d)
    return (linear(s, d) + linear(vit_dim, d) + (2 + cams * tokens) * d  # state token, image projection, positions
            + d + linear(s, d) + linear(a, d) + (2 + ta) * d + cvae * enc_layer  # CVAE encoder
            + linear(d, 2 * latent) + linear(latent, d)
            + enc * enc_layer + dec * dec_layer + 2 * d + ta * d + linear(d, a))


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("kind", ["diffusion", "act"])
def test_paper_configs_have_the_derived_sizes_and_take_an_optimizer_step(kind):
    policy = build_policy({"kind": kind}, ONE_HAND)
    cfg = policy.config
    vit = vit_params(768, 12, 16, 224)  # ViT-B/16 at 224: 85.8 M (the ViT paper's "86 M")
    assert count(policy.encoder.vit) == vit
    if kind == "diffusion":
        cond = 2 * 768 + cfg.encoder.state_embed_dim
        head = unet_params(26, cond, [256, 512, 1024], 3, 256)
        assert count(policy.unet) == head
        assert count(policy) == vit + linear(3, cfg.encoder.state_embed_dim) + head
    else:
        head = act_params(26, 3, 2, 197, 768, 768, 3200, 32, 48, enc=4, dec=6, cvae=4)
        assert count(policy) == vit + head
    print(f"\n{kind}: ViT-B/16 {vit / 1e6:.1f} M + {'U-Net' if kind == 'diffusion' else 'ACT'} "
          f"{(count(policy) - vit) / 1e6:.1f} M = {count(policy) / 1e6:.1f} M parameters")
    # One AdamW step (the paper's optimizer) on one sample at 224 x 224: every weight gets a gradient and moves.
    batch = make_batch(ONE_HAND, 1, size=224)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=3e-4, betas=(0.95, 0.999), fused=True)  # fused: 10x faster
    before = {n: p.detach().clone() for n, p in policy.named_parameters()
              if n in ("encoder.vit.patch_embed.proj.weight", "unet.head.weight", "action_head.weight")}
    loss, _ = policy.compute_loss(batch)
    loss.backward()
    assert math.isfinite(loss.item()) and all(p.grad is not None for p in policy.parameters())
    optimizer.step()
    params = dict(policy.named_parameters())
    assert len(before) == 2 and all(not torch.equal(params[n], p) for n, p in before.items())


# --- learning -----------------------------------------------------------------------------------------------

def eval_loss(policy, batch, seeds=range(8)) -> float:
    """The loss at fixed noise draws, without dropout: comparable before and after training."""
    policy.eval()
    losses = []
    for s in seeds:
        torch.manual_seed(1000 + s)
        losses.append(policy.compute_loss(batch)[1])
    policy.train()
    return {k: sum(x[k] for x in losses) / len(losses) for k in losses[0]}


def fit(policy, batch, steps: int, lr: float) -> None:
    optimizer = torch.optim.AdamW(policy.parameters(), lr=lr, weight_decay=0.0, fused=True)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    torch.manual_seed(0)
    for _ in range(steps):
        loss, _ = policy.compute_loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()


def check_chunks_match(policy, samples) -> tuple[float, float]:
    """(error to each sample's own target, error to the other sample's target) of predicted chunks."""
    policy.eval()
    pred = policy.predict_action(obs_of(samples), generator=torch.Generator().manual_seed(0))
    mask = samples["action_mask"] & samples["action_mask"].flip(0)  # steps real in both samples
    own = mean_abs_error(pred, samples["action"], mask)
    other = mean_abs_error(pred, samples["action"].flip(0), mask)
    return own, other


def test_tiny_diffusion_overfits_a_small_batch(one_thread, seed: int = 0):  # seeds 0-3 tried: all pass
    torch.manual_seed(seed)
    config = tiny("diffusion", dropout=0.0)
    config.diffusion.down_dims = [64, 128]  # two U-Net levels, not three: the same fit in half the time
    policy = build_policy(config, ONE_HAND)
    samples = make_batch(ONE_HAND, 2, seed=seed)
    batch = {k: v.repeat(2, *[1] * (v.ndim - 1)) for k, v in samples.items()}  # 2 noise draws of each per step
    before = eval_loss(policy, batch)["loss"]
    untrained, _ = check_chunks_match(policy, samples)
    fit(policy, batch, steps=300, lr=3e-3)
    after = eval_loss(policy, batch)["loss"]
    own, other = check_chunks_match(policy, samples)
    print(f"\ndiffusion: loss {before:.3f} -> {after:.4f}; DDIM chunk error {untrained:.3f} -> {own:.3f} "
          f"(other sample's chunk: {other:.3f})")
    assert after * 10 <= before
    # 16 DDIM steps from noise land near each sample's own chunk, so the observation is what decides.
    assert own <= 0.3 and own <= 0.5 * untrained and own <= 0.6 * other


def test_tiny_act_overfits_a_small_batch(one_thread, seed: int = 0):  # seeds 0-3 tried: all pass
    torch.manual_seed(seed)
    policy = build_policy(tiny("act", dropout=0.0), ONE_HAND)
    samples = make_batch(ONE_HAND, 2, seed=seed)
    before = eval_loss(policy, samples)
    fit(policy, samples, steps=100, lr=2e-3)
    after = eval_loss(policy, samples)
    own, other = check_chunks_match(policy, samples)
    print(f"\nact: loss {before['loss']:.3f} -> {after['loss']:.4f} (L1 {before['l1']:.3f} -> {after['l1']:.4f}); "
          f"chunk error {own:.3f} (other sample's chunk: {other:.3f})")
    assert after["loss"] * 10 <= before["loss"] and after["l1"] * 10 <= before["l1"]
    assert own <= 0.1 and own <= 0.2 * other


# --- masking ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["diffusion", "act"])
def test_padded_steps_do_not_enter_the_loss(kind):
    policy = build_policy(tiny(kind), ONE_HAND)  # dropout on: the seed fixes it as it fixes the noise
    batch = make_batch(ONE_HAND, 3)  # the last sample is padded past its episode's end
    mask = batch["action_mask"]
    mask[0, 10:13] = False  # and invalid steps inside an episode are masked too (docs: "A sample and a batch")

    def loss_of(action):
        torch.manual_seed(7)
        return policy.compute_loss({**batch, "action": action})[0]

    garbage = torch.where(mask[..., None], batch["action"], torch.full_like(batch["action"], 5.0))
    assert not torch.equal(garbage, batch["action"])
    assert torch.equal(loss_of(batch["action"]), loss_of(garbage))
    real = batch["action"].clone()
    real[-1, 0] += 0.5  # a real step of the padded sample: the loss sees it
    assert not torch.equal(loss_of(batch["action"]), loss_of(real))


# --- encoder weights ----------------------------------------------------------------------------------------

def donor(size: int = SMALL, embed_dim: int = 64, classes: int = 10) -> torch.nn.Module:
    """A timm ViT like a classification checkpoint of the tiny encoder's shape (with a classifier head)."""
    return timm.create_model("vit_tiny_patch16_224", pretrained=False, num_classes=classes, img_size=size,
                             patch_size=16, embed_dim=embed_dim, depth=2, num_heads=2)


def with_weights(path: Path) -> PolicyConfig:
    return dataclasses.replace(tiny("diffusion"), encoder=dataclasses.replace(tiny("diffusion").encoder,
                                                                               weights=path))


def test_encoder_weights_load_from_a_local_file(tmp_path):
    from safetensors.torch import save_file
    source = donor()
    state = source.state_dict()
    files = {"plain.pth": state, "ddp.pt": {"model": {f"module.{k}": v for k, v in state.items()}},
             "lightning.ckpt": {"state_dict": state, "epoch": 3}}
    for name, data in files.items():
        torch.save(data, tmp_path / name)
    save_file(state, str(tmp_path / "hub.safetensors"))
    for name in [*files, "hub.safetensors"]:
        vit = build_policy(with_weights(tmp_path / name), ONE_HAND).encoder.vit
        loaded = vit.state_dict()
        assert all(torch.equal(loaded[k], state[k]) for k in loaded), name
        assert not any(k.startswith("head.") and v.numel() for k, v in loaded.items())  # classifier dropped
    # A checkpoint saved at 224 x 224 loads into the 64 x 64 encoder: timm resamples its position embeddings.
    torch.save(donor(size=224).state_dict(), tmp_path / "at224.pth")
    vit = build_policy(with_weights(tmp_path / "at224.pth"), ONE_HAND).encoder.vit
    assert vit.pos_embed.shape == (1, 17, 64)


def test_an_unfitting_weights_file_is_one_clear_line(tmp_path):
    wide = tmp_path / "wide.pth"
    torch.save(donor(embed_dim=96).state_dict(), wide)
    partial = tmp_path / "partial.pth"
    torch.save({k: v for k, v in donor().state_dict().items() if not k.startswith("blocks.1.")}, partial)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint at all")
    listing = tmp_path / "list.pth"
    torch.save([torch.zeros(3)], listing)
    cases = [(tmp_path / "absent.pth", "no such file"), (wide, "of the wrong shape (first: cls_token (1, 1, 96)"),
             (partial, "missing (first: blocks.1."), (junk, "not a readable weights file"),
             (listing, "holds no state dict")]
    for path, message in cases:
        with pytest.raises(EncoderWeightsError) as e:
            build_policy(with_weights(path), ONE_HAND)
        text = str(e.value)
        assert str(path) in text and message in text and "\n" not in text, text


# --- no network ---------------------------------------------------------------------------------------------

def test_building_and_loading_never_touch_the_network(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    import huggingface_hub.constants
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    for var in ("HF_HOME", "TORCH_HOME", "XDG_CACHE_HOME"):  # any download would have to land here
        monkeypatch.setenv(var, str(tmp_path / "cache" / var))
    attempts: list[str] = []

    def refuse(*args, **kwargs):
        attempts.append(repr(args[:2]))
        raise OSError("network access in a test")

    monkeypatch.setattr(socket.socket, "connect", lambda self, *a: refuse(*a))
    monkeypatch.setattr(socket, "create_connection", refuse)
    monkeypatch.setattr(socket, "getaddrinfo", refuse)
    with pytest.raises(OSError):  # the guard itself works
        socket.create_connection(("127.0.0.1", 9))
    attempts.clear()

    torch.save(donor().state_dict(), tmp_path / "vit.pth")
    assert count(build_vit(EncoderConfig())) == vit_params(768, 12, 16, 224)  # the paper's ViT-B/16, by name
    for kind in ("diffusion", "act"):
        cfg = dataclasses.replace(with_weights(tmp_path / "vit.pth"), kind=kind)
        policy = build_policy(cfg, ONE_HAND).eval()
        policy.predict_action(obs_of(make_batch(ONE_HAND, 1)))
    assert attempts == []
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").rglob("*"))
