"""Build a policy from its config (a PolicyConfig or the dict a checkpoint or YAML file holds) and its shapes."""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from trainer.policy.act import ActPolicy
from trainer.policy.config import PolicyConfig, PolicyShapes, config_from_dict
from trainer.policy.diffusion import DiffusionPolicy
from trainer.policy.encoder import Policy

POLICIES: dict[str, type[Policy]] = {"diffusion": DiffusionPolicy, "act": ActPolicy}


def build_policy(config: PolicyConfig | Mapping[str, Any], shapes: PolicyShapes | Mapping[str, Any],
                 load_weights: bool = True) -> Policy:
    """A new policy of `config.kind` ("diffusion" | "act") for data of `shapes`.

    `config` may be partial (missing settings keep the paper's defaults). `load_weights=False` skips the
    encoder's `weights` file: for rebuilding from a checkpoint (`build_policy(**policy.spec(), load_weights=False)`
    then load_state_dict), whose weights replace the file's anyway. Bad settings raise PolicyConfigError, a
    missing or unfitting weights file EncoderWeightsError, one line each."""
    cfg = config_from_dict(PolicyConfig, config)
    shp = config_from_dict(PolicyShapes, shapes, where="shapes.")
    return POLICIES[cfg.kind](cfg, shp, load_weights=load_weights)
