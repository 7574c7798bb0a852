"""One training loop for every model, self-describing checkpoints, exact resume, DDP on CPU or GPU."""

from anytraj.training.checkpoint import (
    CheckpointError,
    TrainingState,
    load_checkpoint,
    load_training_state,
    load_weights,
    model_type_of,
    register_model,
    registered_models,
    save_checkpoint,
    save_training_state,
)
from anytraj.training.config import TrainConfig
from anytraj.training.loop import TrainResult, train
from anytraj.training.optim import lr_factor, make_scheduler, schedule_steps

__all__ = [
    "CheckpointError",
    "TrainConfig",
    "TrainResult",
    "TrainingState",
    "load_checkpoint",
    "load_training_state",
    "load_weights",
    "lr_factor",
    "make_scheduler",
    "model_type_of",
    "register_model",
    "registered_models",
    "save_checkpoint",
    "save_training_state",
    "schedule_steps",
    "train",
]
