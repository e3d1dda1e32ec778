"""Training data for co-training: the dataset reader, samples, per-dataset normalizers, the
co-training sampler, image augmentation and the DataLoader factory (docs/TRAINING.md, "Data")."""
from trainer.data.augment import AugmentConfig, decode_jpeg, eval_image
from trainer.data.loader import (
                                 EMBODIMENT_CODE,
                                 CoTrainingDataset,
                                 CoTrainingLoader,
                                 DataConfig,
                                 DatasetSpec,
                                 make_loader,
                                 open_datasets,
)
from trainer.data.normalize import Normalizer, fit_normalizer
from trainer.data.replay import DataError, ReplayBuffer
from trainer.data.sampler import CoTrainingSampler, robot_count

__all__ = ["EMBODIMENT_CODE", "AugmentConfig", "CoTrainingDataset", "CoTrainingLoader", "CoTrainingSampler",
           "DataConfig", "DataError", "DatasetSpec", "Normalizer", "ReplayBuffer", "decode_jpeg", "eval_image",
           "fit_normalizer", "make_loader", "open_datasets", "robot_count"]
