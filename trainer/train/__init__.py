"""Co-training: the training loop, its config, checkpoints, validation and DDP (docs/TRAINING.md "Training")."""
from trainer.train.checkpoint import (
           CheckpointError,
           latest_checkpoint,
           list_checkpoints,
           load_checkpoint,
)
from trainer.train.config import (
           EmaConfig,
           OptimizerConfig,
           TrainConfig,
           ValidationConfig,
           load_train_config,
)
from trainer.train.loop import TrainingError, TrainSummary, train

__all__ = ["CheckpointError", "EmaConfig", "OptimizerConfig", "TrainConfig", "TrainSummary", "TrainingError",
           "ValidationConfig", "latest_checkpoint", "list_checkpoints", "load_checkpoint", "load_train_config", "train"]
