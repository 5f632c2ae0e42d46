"""Training a refiner outside the benchmarks: the config, the training pairs and the resumable,
data-parallel loop behind ``mapdiffusion train-refiner``."""

from mapdiffusion.training.config import (
    FIELD_DOCS,
    DataSpec,
    ModelSpec,
    ScheduleSpec,
    TrainConfig,
    load_train_config,
)
from mapdiffusion.training.pairs import TrainingPairs, build_pairs, pairs_from_files, pairs_from_folder
from mapdiffusion.training.trainer import TrainResult, train_refiner, validation_metric

__all__ = [
    "FIELD_DOCS",
    "DataSpec",
    "ModelSpec",
    "ScheduleSpec",
    "TrainConfig",
    "TrainResult",
    "TrainingPairs",
    "build_pairs",
    "load_train_config",
    "pairs_from_files",
    "pairs_from_folder",
    "train_refiner",
    "validation_metric",
]
