"""The one trainer shared by behaviour cloning and online RL (see docs/policy.md, "Trainer")."""

from any2policy.train.config import (
    OptimConfig,
    TrainConfig,
    config_hash,
    from_dict,
    load_yaml,
    save_yaml,
    to_dict,
)
from any2policy.train.trainer import DataSource, Dist, OfflineData, StepContext, Trainer, TrainingDiverged

__all__ = ["DataSource", "Dist", "OfflineData", "OptimConfig", "StepContext", "TrainConfig", "Trainer",
           "TrainingDiverged", "config_hash", "from_dict", "load_yaml", "save_yaml", "to_dict"]
