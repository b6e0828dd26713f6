"""``TrainConfig``: the options of a training run, checked on construction.

Defaults suit the ``small`` ReCAT policy on a 2-core CPU. ``resolved()`` replaces the ``"auto"``
choices by what this machine will use; that resolved form is what a run writes to
``out_dir/train_config.json`` and into every checkpoint.

Examples:
    >>> cfg = TrainConfig(steps=10, warmup_steps=2, device="cpu")
    >>> cfg.resolved().amp
    'off'
    >>> TrainConfig.from_dict(cfg.to_dict()) == cfg
    True
    >>> TrainConfig(steps=0)
    Traceback (most recent call last):
    ...
    ValueError: steps: expected an integer >= 1, got 0
"""

from __future__ import annotations

import difflib
import importlib.util
import os
from dataclasses import asdict, dataclass, fields, replace

import torch

LOGGERS = ("csv", "tensorboard", "wandb", "none")
AMP = ("auto", "bf16", "off")
_LOGGER_PACKAGES = {"tensorboard": "tensorboard", "wandb": "wandb"}


@dataclass(frozen=True)
class TrainConfig:
    """Options of a training run (optimizer, schedule, EMA, logging, checkpoints, device)."""

    steps: int = 2000
    """total optimizer steps of the run"""
    batch_size: int = 16
    """samples per batch on each rank (read by the batch function the caller builds)"""
    lr: float = 3e-4
    """peak AdamW learning rate"""
    weight_decay: float = 1e-4
    """AdamW decoupled weight decay"""
    warmup_steps: int = 100
    """steps of linear warmup from lr / warmup_steps to lr"""
    min_lr_ratio: float = 0.1
    """cosine floor: the last step runs at lr * min_lr_ratio"""
    grad_clip: float = 1.0
    """max global gradient norm (0 disables clipping; the norm is still logged)"""
    ema_decay: float = 0.995
    """decay of the EMA weights, in [0, 1) (0 disables EMA)"""
    seed: int = 0
    """seed of the torch / numpy / python RNGs and of the batch generator (plus the rank)"""
    log_every: int = 50
    """log loss, lr, grad norm and steps/s every this many steps (and at the last step)"""
    checkpoint_every: int = 500
    """write a checkpoint every this many steps (and at the last step)"""
    keep_last: int = 2
    """number of checkpoints kept under out_dir/checkpoints"""
    out_dir: str = "runs/train"
    """run folder: train_config.json, checkpoints/, logs/"""
    logger: str = "csv"
    """TorchRL logger: csv, tensorboard, wandb (when installed) or none"""
    amp: str = "auto"
    """autocast: auto (bf16 on CUDA, off on CPU), bf16 or off"""
    device: str = "auto"
    """torch device: auto (cuda:LOCAL_RANK when CUDA is available, else cpu), cpu, cuda, ..."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "checkpoint_every", "keep_last"):
            _check_int(name, getattr(self, name), 1)
        _check_int("warmup_steps", self.warmup_steps, 0)
        _check_int("seed", self.seed, 0)
        if self.warmup_steps > self.steps:
            raise ValueError(
                f"warmup_steps: expected at most steps={self.steps}, got {self.warmup_steps}"
            )
        if not self.lr > 0:
            raise ValueError(f"lr: expected a positive float, got {self.lr}")
        if not self.weight_decay >= 0:
            raise ValueError(f"weight_decay: expected a float >= 0, got {self.weight_decay}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"min_lr_ratio: expected a float in [0, 1], got {self.min_lr_ratio}")
        if not self.grad_clip >= 0:
            raise ValueError(f"grad_clip: expected a float >= 0, got {self.grad_clip}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay: expected a float in [0, 1), got {self.ema_decay}")
        if self.logger not in LOGGERS:
            raise ValueError(f"logger: expected one of {LOGGERS}, got {self.logger!r}")
        package = _LOGGER_PACKAGES.get(self.logger)
        if package is not None and importlib.util.find_spec(package) is None:
            raise ValueError(
                f"logger: {self.logger!r} needs the {package!r} package, which is not "
                "installed (pip install it, or use logger='csv')"
            )
        if self.amp not in AMP:
            raise ValueError(f"amp: expected one of {AMP}, got {self.amp!r}")
        if self.device != "auto":
            try:
                torch.device(self.device)
            except RuntimeError as err:
                raise ValueError(f"device: not a torch device: {self.device!r}") from err

    def resolved(self) -> TrainConfig:
        """A copy with ``device`` and ``amp`` set to what this process uses."""
        device = self.device
        if device == "auto":
            local_rank = int(os.environ.get("LOCAL_RANK", "0"))
            device = f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu"
        amp = self.amp
        if amp == "auto":
            amp = "bf16" if torch.device(device).type == "cuda" else "off"
        return replace(self, device=device, amp=amp)

    def to_dict(self) -> dict:
        """The fields as a JSON-ready dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        """Build from ``to_dict()`` output; an unknown key is an error naming the closest field."""
        names = [f.name for f in fields(cls)]
        for key in data:
            if key not in names:
                close = difflib.get_close_matches(key, names, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise ValueError(f"{key}: not a TrainConfig field{hint}")
        return cls(**data)


def _check_int(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
