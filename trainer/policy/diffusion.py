"""Diffusion Policy: a ViT-conditioned 1-D U-Net denoises the normalized action chunk.

Training: DDPM (diffusers' DDPMScheduler, 100 steps, squaredcos_cap_v2 as Diffusion Policy) noises the chunk
at a random step and the U-Net predicts the noise; the loss is the MSE over real chunk steps only
(`action_mask`). Inference: DDIM (diffusers' DDIMScheduler, 16 steps) from Gaussian noise.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from torch import Tensor

from trainer.policy.config import PolicyConfig, PolicyShapes
from trainer.policy.encoder import ObsEncoder, Policy, fill_padding, masked_mean
from trainer.policy.unet import ConditionalUnet1D


class DiffusionPolicy(Policy):
    kind = "diffusion"

    def __init__(self, config: PolicyConfig, shapes: PolicyShapes, load_weights: bool = True):
        super().__init__(config, shapes)
        d = config.diffusion
        self.encoder = ObsEncoder(config.encoder, shapes, config.encoder.state_embed_dim, load_weights)
        self.unet = ConditionalUnet1D(shapes.action_dim, self.encoder.out_dim, d)
        schedule = dict(num_train_timesteps=d.train_steps, beta_schedule=d.beta_schedule, clip_sample=d.clip_sample,
                        prediction_type=d.prediction)
        self.train_scheduler = DDPMScheduler(**schedule)
        # set_alpha_to_one / steps_offset 0: the last DDIM step lands on the clean sample (Diffusion Policy's choice).
        self.eval_scheduler = DDIMScheduler(**schedule, set_alpha_to_one=True, steps_offset=0)

    def compute_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
        images, state = self.check_batch(batch, with_action=True)
        mask = batch["action_mask"]
        action = fill_padding(batch["action"], mask)
        cond = self.encoder(images, state)
        noise = torch.randn_like(action)
        steps = torch.randint(0, self.config.diffusion.train_steps, (action.shape[0],), device=action.device)
        noisy = self.train_scheduler.add_noise(action, noise, steps)
        pred = self.unet(noisy, steps, cond)
        target = noise if self.config.diffusion.prediction == "epsilon" else action
        loss = masked_mean((pred - target) ** 2, mask)
        return loss, {"loss": float(loss.detach())}

    @torch.no_grad()
    def predict_action(self, obs: Mapping[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """(B, Ta, A) normalized action chunks; call .eval() first (dropout), `generator` for repeatable noise."""
        images, state = self.check_batch(obs, with_action=False)
        cond = self.encoder(images, state)
        shape = (images.shape[0], self.config.horizon, self.shapes.action_dim)
        sample = torch.randn(shape, generator=generator, device=generator.device if generator else images.device)
        sample = sample.to(images.device)
        scheduler = self.eval_scheduler
        scheduler.set_timesteps(self.config.diffusion.eval_steps, device=images.device)
        for t in scheduler.timesteps:
            out = self.unet(sample, t.to(images.device), cond)
            # float32 between steps: under bf16 autocast the 16 updates would otherwise round the chunk each time.
            sample = scheduler.step(out.float(), t, sample).prev_sample
        return sample
