"""The 1-D conditional U-Net that denoises an action chunk (the Diffusion Policy architecture, our own code).

Time runs along the convolution axis: a chunk (B, Ta, A) is treated as A channels over Ta steps. Every
residual block is conditioned by FiLM (a per-channel scale and bias) computed from one global vector: the
diffusion step's embedding concatenated with the observation features. Down path: two FiLM blocks per level
then a stride-2 convolution (none after the last level); up path: a transposed convolution back to the
level's length, the level's skip features concatenated, two FiLM blocks.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from trainer.policy.config import DiffusionConfig


class StepEmbedding(nn.Module):
    """Sinusoidal embedding of the integer diffusion step (as in transformers' positions), then an MLP."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / max(half - 1, 1))
        angles = t.float().unsqueeze(1) * freqs.unsqueeze(0)
        emb = torch.cat([angles.sin(), angles.cos()], dim=1)
        if self.dim % 2:
            emb = F.pad(emb, (0, 1))
        return self.mlp(emb)


def conv_block(c_in: int, c_out: int, kernel: int, groups: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class FiLMBlock(nn.Module):
    """conv block -> FiLM (x * (1 + scale) + bias) -> dropout -> conv block, plus a residual path."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int, dropout: float):
        super().__init__()
        self.conv1 = conv_block(c_in, c_out, kernel, groups)
        self.conv2 = conv_block(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.dropout = nn.Dropout(dropout)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        # (1 + scale): a zero FiLM output leaves the features as they are, so early training is stable.
        h = self.conv1(x) * (1.0 + scale) + bias
        return self.conv2(self.dropout(h)) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """(noisy chunk (B, Ta, A), step (B,), condition (B, G)) -> (B, Ta, A): the predicted noise (or chunk)."""

    def __init__(self, action_dim: int, cond_dim: int, cfg: DiffusionConfig):
        super().__init__()
        dims, k, g, p = list(cfg.down_dims), cfg.kernel_size, cfg.n_groups, cfg.dropout
        self.step_embed = StepEmbedding(cfg.diffusion_step_embed_dim)
        film = cfg.diffusion_step_embed_dim + cond_dim
        self.down = nn.ModuleList()
        c_in = action_dim
        for i, c in enumerate(dims):
            last = i == len(dims) - 1
            self.down.append(nn.ModuleList([
                FiLMBlock(c_in, c, film, k, g, p), FiLMBlock(c, c, film, k, g, p),
                nn.Identity() if last else nn.Conv1d(c, c, 3, stride=2, padding=1)]))
            c_in = c
        self.mid = nn.ModuleList([FiLMBlock(dims[-1], dims[-1], film, k, g, p) for _ in range(2)])
        self.up = nn.ModuleList()
        for i in reversed(range(len(dims) - 1)):  # back up to each level that was downsampled
            self.up.append(nn.ModuleList([
                nn.ConvTranspose1d(dims[i + 1], dims[i + 1], 4, stride=2, padding=1),  # exactly doubles the length
                FiLMBlock(dims[i + 1] + dims[i], dims[i], film, k, g, p), FiLMBlock(dims[i], dims[i], film, k, g, p)]))
        # A linear read-out of the residual stream (Diffusion Policy puts a GroupNorm + Mish block before it). At
        # high noise the target noise is nearly the input itself, which a linear path reproduces exactly, while a
        # normalisation last had to be learnt around: the tiny model then reproduced its input 7x worse after 300
        # steps, and its DDIM samples stayed far from the data it had fitted.
        self.head = nn.Conv1d(dims[0], action_dim, 1)
        self.length_multiple = 2 ** (len(dims) - 1)

    def forward(self, sample: Tensor, step: Tensor, cond: Tensor) -> Tensor:
        length = sample.shape[1]
        x = sample.transpose(1, 2)  # (B, A, Ta)
        pad = -length % self.length_multiple
        if pad:  # any horizon works: pad to a length every level halves exactly, crop at the end
            x = F.pad(x, (0, pad), mode="replicate")
        if step.ndim == 0:
            step = step.expand(sample.shape[0])
        c = torch.cat([self.step_embed(step), cond], dim=1)
        skips = []
        for block1, block2, downsample in self.down:
            x = block2(block1(x, c), c)
            skips.append(x)
            x = downsample(x)
        skips.pop()  # the deepest level feeds the middle blocks directly
        for block in self.mid:
            x = block(x, c)
        for upsample, block1, block2 in self.up:
            x = torch.cat([upsample(x), skips.pop()], dim=1)
            x = block2(block1(x, c), c)
        return self.head(x)[..., :length].transpose(1, 2)
