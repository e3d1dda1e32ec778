"""Inference for the robot (docs/TRAINING.md "Inference"): a checkpoint loaded as a PolicyRunner, chunks in
robot units, temporal ensembling, and the policy socket (server and client).

Only the numpy parts are imported here, so the robot-side client does not pull in torch:
    from trainer.infer import PolicyClient                  # robot controller
    from trainer.infer.runner import PolicyRunner           # needs torch
    from trainer.infer.server import PolicyServer
"""
from trainer.infer.chunk import (ActionChunk, Observation, ObservationError, absolute_targets,
                                 relative_actions)
from trainer.infer.client import PolicyClient, PolicyServerError
from trainer.infer.ensemble import EnsembleConfig, TemporalEnsembler
from trainer.infer.wire import Limits, WireError

__all__ = ["ActionChunk", "EnsembleConfig", "Limits", "Observation", "ObservationError", "PolicyClient",
           "PolicyServerError", "TemporalEnsembler", "WireError", "absolute_targets", "relative_actions"]
