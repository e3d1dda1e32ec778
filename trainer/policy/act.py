"""ACT (Action Chunking with Transformers, Zhao et al. 2023) on the shared ViT encoder.

Training: a CVAE encoder reads [CLS, state, the action chunk] (padded chunk steps masked out of its
attention) and gives a Gaussian latent z; the transformer encoder reads [z, state, image tokens], and the
decoder's Ta learned queries read the encoder's output and give the chunk. Loss: L1 over real chunk steps +
kl_weight x KL(q(z | chunk, state) || N(0, I)). Inference: z = 0 (the prior's mean), deterministic.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from trainer.policy.config import PolicyConfig, PolicyShapes
from trainer.policy.encoder import ObsEncoder, Policy, fill_padding, masked_mean


def _encoder_stack(dim: int, heads: int, ff: int, dropout: float, layers: int) -> nn.TransformerEncoder:
    # Post-norm with ReLU, as ACT's DETR transformer; nested tensors off (they only apply at inference).
    layer = nn.TransformerEncoderLayer(dim, heads, ff, dropout, activation="relu", batch_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class ActPolicy(Policy):
    kind = "act"

    def __init__(self, config: PolicyConfig, shapes: PolicyShapes, load_weights: bool = True):
        super().__init__(config, shapes)
        a, horizon = config.act, config.horizon
        state_in = shapes.state_steps * shapes.state_dim
        self.encoder = ObsEncoder(config.encoder, shapes, a.dim, load_weights)  # its state projection -> a token
        self.image_proj = nn.Linear(self.encoder.feature_dim, a.dim)
        per_camera = self.encoder.tokens_per_camera if a.image_tokens == "patches" else 1
        n_image = len(shapes.cameras) * per_camera
        # Learned position embeddings: which camera and which patch each token is (+ the latent and state slots).
        self.obs_pos = nn.Parameter(torch.zeros(1, 2 + n_image, a.dim))
        # CVAE encoder (training only)
        self.cvae_cls = nn.Parameter(torch.zeros(1, 1, a.dim))
        self.cvae_state = nn.Linear(state_in, a.dim)
        self.cvae_action = nn.Linear(shapes.action_dim, a.dim)
        self.cvae_pos = nn.Parameter(torch.zeros(1, 2 + horizon, a.dim))
        self.cvae = _encoder_stack(a.dim, a.heads, a.ff_dim, a.dropout, a.cvae_layers)
        self.latent_head = nn.Linear(a.dim, 2 * a.latent_dim)  # -> mean, log variance
        self.latent_proj = nn.Linear(a.latent_dim, a.dim)
        # Transformer encoder-decoder
        self.transformer_encoder = _encoder_stack(a.dim, a.heads, a.ff_dim, a.dropout, a.enc_layers)
        dec_layer = nn.TransformerDecoderLayer(a.dim, a.heads, a.ff_dim, a.dropout, activation="relu",
                                               batch_first=True)
        self.transformer_decoder = nn.TransformerDecoder(dec_layer, a.dec_layers, norm=nn.LayerNorm(a.dim))
        self.queries = nn.Parameter(torch.zeros(1, horizon, a.dim))
        self.action_head = nn.Linear(a.dim, shapes.action_dim)
        for p in (self.obs_pos, self.cvae_cls, self.cvae_pos, self.queries):
            nn.init.trunc_normal_(p, std=0.02)

    def _latent(self, state: Tensor, action: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        b = state.shape[0]
        tokens = torch.cat([self.cvae_cls.expand(b, -1, -1), self.cvae_state(state.flatten(1)).unsqueeze(1),
                            self.cvae_action(action)], dim=1) + self.cvae_pos
        ignore = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=mask.device), ~mask], dim=1)
        out = self.cvae(tokens, src_key_padding_mask=ignore)
        mu, logvar = self.latent_head(out[:, 0]).chunk(2, dim=1)
        return mu, logvar

    def _decode(self, images: Tensor, state: Tensor, z: Tensor) -> Tensor:
        if self.config.act.image_tokens == "patches":
            image = self.encoder.image_tokens(images).flatten(1, 2)  # (B, C*N, D) in camera order
        else:
            image = self.encoder.image_features(images)  # (B, C, D)
        tokens = torch.cat([self.latent_proj(z).unsqueeze(1), self.encoder.state_features(state).unsqueeze(1),
                            self.image_proj(image)], dim=1) + self.obs_pos
        memory = self.transformer_encoder(tokens)
        out = self.transformer_decoder(self.queries.expand(images.shape[0], -1, -1), memory)
        return self.action_head(out)

    def compute_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        images, state = self.check_batch(batch, with_action=True)
        mask = batch["action_mask"]
        action = fill_padding(batch["action"], mask)
        mu, logvar = self._latent(state, action, mask)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()  # reparameterisation
        pred = self._decode(images, state, z)
        l1 = masked_mean((pred - action).abs(), mask)
        # KL of N(mu, sigma^2) from N(0, I), summed over latent dimensions, averaged over the batch (as ACT).
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(dim=1).mean()
        loss = l1 + self.config.act.kl_weight * kl
        return loss, {"loss": float(loss.detach()), "l1": float(l1.detach()), "kl": float(kl.detach())}

    @torch.no_grad()
    def predict_action(self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """(B, Ta, A) normalized action chunks with z = 0; call .eval() first (dropout). `generator` is unused."""
        images, state = self.check_batch(obs, with_action=False)
        z = torch.zeros(images.shape[0], self.config.act.latent_dim, device=state.device, dtype=state.dtype)
        return self._decode(images, state, z)
