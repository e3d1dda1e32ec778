"""Policies for co-training: the shared ViT encoder, the diffusion U-Net policy and ACT (docs/TRAINING.md "Policies").

Every policy takes the normalized batches of trainer.data: `compute_loss(batch) -> (loss, floats)` and
`predict_action(obs) -> (B, Ta, action_dim)` normalized chunks."""
from trainer.policy.act import ActPolicy
from trainer.policy.build import POLICIES, build_policy
from trainer.policy.config import (ActConfig, DiffusionConfig, EncoderConfig, PolicyConfig, PolicyConfigError,
                                   PolicyShapes, config_from_dict, config_to_dict)
from trainer.policy.diffusion import DiffusionPolicy
from trainer.policy.encoder import (BatchError, EncoderWeightsError, ObsEncoder, Policy, build_vit,
                                    load_vit_weights, read_state_dict)

__all__ = ["ActConfig", "ActPolicy", "BatchError", "DiffusionConfig", "DiffusionPolicy", "EncoderConfig",
           "EncoderWeightsError", "ObsEncoder", "POLICIES", "Policy", "PolicyConfig", "PolicyConfigError",
           "PolicyShapes", "build_policy", "build_vit", "config_from_dict", "config_to_dict", "load_vit_weights",
           "read_state_dict"]
