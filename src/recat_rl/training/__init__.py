"""Training: a generic resumable trainer, atomic checkpoints, torchrun data parallelism.

``Trainer(model, loss_fn, batches, TrainConfig(...)).fit()`` trains with AdamW, warmup +
cosine, gradient clipping, EMA weights, TorchRL logging and atomic checkpoints under
``out_dir``; ``fit(resume=True)`` continues the latest checkpoint bit-identically on CPU.

Examples:
    >>> from recat_rl.training import TrainConfig
    >>> TrainConfig().logger
    'csv'
"""

from recat_rl.training.checkpoint import (
    Checkpoint,
    CheckpointError,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    save_checkpoint,
)
from recat_rl.training.config import TrainConfig
from recat_rl.training.distributed import DistInfo
from recat_rl.training.schedule import warmup_cosine
from recat_rl.training.trainer import Trainer

__all__ = [
    "Checkpoint",
    "CheckpointError",
    "DistInfo",
    "TrainConfig",
    "Trainer",
    "latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "save_checkpoint",
    "warmup_cosine",
]
