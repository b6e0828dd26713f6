"""``Trainer``: a generic, resumable, ``torchrun``-ready loop around a loss on TensorDict batches.

One step ``n = 1, ..., steps``::

    batch = batches(n - 1, generator)         # reproducible from the seeded generator
    out   = loss_fn(batch)                    # under bf16 autocast on CUDA (config.amp)
    loss  = sum of out's "loss_*" entries     # a TorchRL LossModule's TensorDict (or out itself)
    loss.backward(); g = clip_grad_norm_(params, grad_clip)
    AdamW step at lr * f(n)                   # warmup + cosine (recat_rl.training.schedule)
    ema <- ema_decay * ema + (1 - ema_decay) * params   # torch.optim.swa_utils.AveragedModel

``loss_fn`` is a TorchRL ``LossModule`` (e.g. :class:`~recat_rl.training.loss.ReCATLoss`),
or any callable returning such a TensorDict of named terms or a scalar loss tensor. AdamW decays
only parameters with two or more dimensions (matrices, embeddings), not biases and norm gains.
Every ``log_every`` steps the window's mean loss and the mean of each ``loss_*`` term (averaged
over ranks), the lr, the last gradient norm and steps/s go to the TorchRL logger; every ``checkpoint_every``
steps and at the end a checkpoint is written (:mod:`recat_rl.training.checkpoint`).

Contract with the caller: ``loss_fn`` computes the loss through ``model`` (it may close over
it); every trainable parameter it uses must belong to ``model``. Under ``torchrun`` the trainer
wraps ``model`` and ``loss_fn`` together in ``DistributedDataParallel`` so that gradients are
averaged however ``loss_fn`` reaches the model; each rank seeds its RNGs and batch generator
with ``seed + rank`` and so draws different batches. Only rank 0 writes files.

``fit(resume=True)`` reloads the latest checkpoint of ``out_dir`` (weights, EMA, optimizer,
scheduler, every RNG state of every rank) and continues: on CPU it ends with exactly the
parameters of an uninterrupted run. ``fit()`` on a folder that already holds a checkpoint is
an error (nothing is overwritten).

Examples:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> model = torch.nn.Linear(2, 1)
    >>> def batches(step, gen):
    ...     x = torch.randn(8, 2, generator=gen)
    ...     return TensorDict({"x": x, "y": x.sum(-1, keepdim=True)}, [8])
    >>> def loss_fn(td):
    ...     return (model(td["x"]) - td["y"]).pow(2).mean()
    >>> cfg = TrainConfig(steps=4, warmup_steps=1, lr=0.1, log_every=2, checkpoint_every=2,
    ...                   out_dir=tempfile.mkdtemp(), device="cpu")
    >>> summary = Trainer(model, loss_fn, batches, cfg).fit()
    >>> summary["step"], Path(summary["checkpoint"]).name
    (4, 'step_4')
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from torchrl.record.loggers import Logger
from tqdm import tqdm

from recat_rl.files import write_json_atomic
from recat_rl.modules.pretrained import load_weights
from recat_rl.training import distributed
from recat_rl.training.checkpoint import (
    EMA,
    MODEL,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from recat_rl.training.config import TrainConfig
from recat_rl.training.loggers import make_logger, progress_bar, progress_enabled, trim_csv
from recat_rl.training.rng import rng_state, seed_all, set_rng_state
from recat_rl.training.schedule import warmup_cosine

TRAIN_CONFIG = "train_config.json"
# Fields that change the math of a step: a resumed run must use the saved values.
RESUME_FIELDS = (
    "batch_size",
    "lr",
    "weight_decay",
    "warmup_steps",
    "min_lr_ratio",
    "grad_clip",
    "ema_decay",
    "seed",
)


LossFn = Callable[[TensorDictBase], Tensor | TensorDictBase]


class _LossModel(nn.Module):
    """``model`` (and ``loss_fn`` when it is a module) with the loss as ``forward``: DDP's unit.

    ``forward(batch) -> (loss, terms)``: ``terms`` the ``loss_*`` entries of a TensorDict output
    (``{}`` for a scalar output) and ``loss`` their sum (or the scalar).
    """

    def __init__(self, model: nn.Module, loss_fn: LossFn) -> None:
        super().__init__()
        self.model = model
        self.loss_fn = loss_fn

    def forward(self, batch: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        out = self.loss_fn(batch)
        if not isinstance(out, TensorDictBase):
            _check_scalar("loss_fn", out)
            return out, {}
        terms = {k: v for k, v in out.items() if isinstance(k, str) and k.startswith("loss_")}
        if not terms:
            raise ValueError(
                f"loss_fn: its TensorDict has no 'loss_*' entry (keys {list(out.keys())})"
            )
        for name, value in terms.items():
            _check_scalar(f"loss_fn: {name!r}", value)
        return sum(terms.values()), terms


def _check_scalar(name: str, loss: object) -> None:
    if not isinstance(loss, Tensor) or loss.ndim != 0 or not loss.is_floating_point():
        shape = list(loss.shape) if isinstance(loss, Tensor) else type(loss).__name__
        raise ValueError(f"{name}: expected a scalar (0-dim) float tensor, got {shape}")


class Trainer:
    """Train ``model`` on ``loss_fn(batches(step, generator))`` as configured by ``config``.

    Args:
        model: the module whose parameters are optimized and checkpointed (moved to the device).
        loss_fn: ``batch -> TensorDict`` of ``loss_*`` terms (a TorchRL ``LossModule``) or
            ``batch -> scalar loss``, computed through ``model``.
        batches: ``(step, generator) -> TensorDictBase``, the batch of 0-based ``step`` drawn
            with ``generator`` only (so that a resumed run draws the same batches).
        config: the run's options.
        model_config: JSON-ready dict that rebuilds ``model`` (saved as ``config.json``).
        extra_state: tensors saved with every checkpoint (e.g. normalization statistics).
    """

    def __init__(
        self,
        model: nn.Module,
        loss_fn: LossFn,
        batches: Callable[[int, torch.Generator], TensorDictBase],
        config: TrainConfig,
        *,
        model_config: dict | None = None,
        extra_state: dict[str, Tensor] | None = None,
    ) -> None:
        if not isinstance(model, nn.Module):
            raise ValueError(f"model: expected a torch.nn.Module, got {type(model).__name__}")
        if not callable(loss_fn):
            raise ValueError("loss_fn: expected a LossModule or a callable batch -> scalar loss")
        if not callable(batches):
            raise ValueError("batches: expected a callable (step, generator) -> TensorDictBase")
        if not isinstance(config, TrainConfig):
            raise ValueError(f"config: expected a TrainConfig, got {type(config).__name__}")
        if model_config is not None and not isinstance(model_config, dict):
            raise ValueError(f"model_config: expected a dict, got {type(model_config).__name__}")
        for key, value in (extra_state or {}).items():
            if not isinstance(value, Tensor):
                raise ValueError(f"extra_state[{key!r}]: expected a tensor, got {type(value)}")
        self.config = config.resolved()
        self.info = distributed.DistInfo.from_env()
        self.device = torch.device(self.config.device)
        if self.device.type == "cuda":
            if not torch.cuda.is_available():
                raise ValueError(
                    f"device: {self.config.device!r} asked for, but CUDA is not available"
                )
            if self.device.index is None:
                self.device = torch.device("cuda", self.info.local_rank)
        self.out_dir = Path(self.config.out_dir)
        self.model = model.to(self.device)
        self.batches = batches
        self.model_config = dict(model_config or {})
        self.extra_state = extra_state
        self._loss_model = _LossModel(self.model, loss_fn).to(self.device)
        self._check_loss_parameters()
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        if not self.params:
            raise ValueError("model: has no trainable parameters (requires_grad is False)")
        self.optimizer = torch.optim.AdamW(
            [
                {"params": [p for p in self.params if p.ndim >= 2]},
                {"params": [p for p in self.params if p.ndim < 2], "weight_decay": 0.0},
            ],
            lr=self.config.lr,
            weight_decay=self.config.weight_decay,
        )
        self.scheduler = warmup_cosine(
            self.optimizer,
            warmup_steps=self.config.warmup_steps,
            total_steps=self.config.steps,
            min_lr_ratio=self.config.min_lr_ratio,
        )
        self.ema: AveragedModel | None = None
        if self.config.ema_decay > 0:
            self.ema = AveragedModel(
                self.model, multi_avg_fn=get_ema_multi_avg_fn(self.config.ema_decay)
            )
        self.generator = torch.Generator()
        self.step = 0

    def _check_loss_parameters(self) -> None:
        own = {id(p) for p in self.model.parameters()}
        foreign = [
            name
            for name, p in self._loss_model.named_parameters()
            if p.requires_grad and id(p) not in own
        ]
        if foreign:
            raise ValueError(
                f"loss_fn: holds trainable parameters outside model ({foreign[:3]} ...); "
                "put them in model so that they are optimized and checkpointed"
            )

    @property
    def ema_model(self) -> nn.Module | None:
        """The EMA copy of ``model`` (``None`` when ``ema_decay`` is 0)."""
        return None if self.ema is None else self.ema.module

    def fit(self, resume: bool = False) -> dict:
        """Train up to ``config.steps``; return the last logged scalars and the checkpoint path.

        Returns a dict with ``step``, ``loss`` (the total), each ``loss_*`` term of a
        ``LossModule``, ``lr``, ``grad_norm``, ``steps_per_s``, ``checkpoint`` (path of the last
        checkpoint) and ``seconds`` (wall time of the loop).
        """
        created = False
        try:
            self.info, created = distributed.init_distributed(self.device)
            return self._fit(resume)
        finally:
            distributed.shutdown(created)

    def _fit(self, resume: bool) -> dict:
        logger = self._start(resume)
        runner = self._loss_model
        if self.info.distributed:
            runner = distributed.wrap_ddp(self._loss_model, self.device)
        self.model.train()
        bar = progress_bar(self.config.steps, self.step, progress_enabled(self.info.is_main))
        try:
            summary = self._loop(runner, logger, bar)
        finally:
            bar.close()
            if logger is not None:
                logger.close()
        distributed.barrier(self.info)
        if summary["checkpoint"] is None:
            latest = latest_checkpoint(self.out_dir)
            summary["checkpoint"] = None if latest is None else str(latest)
        return summary

    def _start(self, resume: bool) -> Logger | None:
        """Restore or seed the state; on rank 0 write the resolved config and open the logger."""
        cfg = self.config
        if resume:
            self._resume()
        else:
            existing = latest_checkpoint(self.out_dir)
            if existing is not None:
                raise ValueError(
                    f"out_dir: {self.out_dir} already holds checkpoint {existing}; pass "
                    "resume=True to continue it, or choose a new out_dir"
                )
            self.generator = seed_all(cfg.seed + self.info.rank)
            self.step = 0
        if not self.info.is_main:
            return None
        self.out_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.out_dir / TRAIN_CONFIG, cfg.to_dict())
        if cfg.logger == "csv":
            trim_csv(self.out_dir, self.step)
        logger = make_logger(cfg.logger, self.out_dir)
        if logger is not None and not resume:
            logger.log_hparams(cfg.to_dict())
        return logger

    def _loop(self, runner: nn.Module, logger: Logger | None, bar: tqdm) -> dict:
        cfg, info = self.config, self.info
        summary = dict.fromkeys(("loss", "lr", "grad_norm", "steps_per_s", "checkpoint"))
        summary["step"] = self.step
        start = window_start = time.perf_counter()
        window: dict[str, Tensor] = {}  # name -> sum over the window's steps
        window_steps = 0
        while self.step < cfg.steps:
            lr = self.scheduler.get_last_lr()[0]
            loss, terms, grad_norm = self._train_step(runner)
            self.step += 1
            for name, value in {"loss": loss, **terms}.items():
                window[name] = window.get(name, 0) + value.detach().float()
            window_steps += 1
            bar.update(1)
            if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                means = {
                    name: distributed.mean_over_ranks(total / window_steps, info).item()
                    for name, total in window.items()
                }
                now = time.perf_counter()
                summary.update(
                    step=self.step,
                    **means,
                    lr=lr,
                    grad_norm=grad_norm.item(),
                    steps_per_s=window_steps / (now - window_start),
                )
                if logger is not None:
                    for name in (*means, "lr", "grad_norm", "steps_per_s"):
                        logger.log_scalar(name, summary[name], step=self.step)
                bar.set_postfix(loss=f"{means['loss']:.4g}", refresh=False)
                window, window_steps, window_start = {}, 0, now
            if self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps:
                summary["checkpoint"] = self._save()
        summary["seconds"] = time.perf_counter() - start
        return summary

    def _train_step(self, runner: nn.Module) -> tuple[Tensor, dict[str, Tensor], Tensor]:
        batch = self.batches(self.step, self.generator)
        if not isinstance(batch, TensorDictBase):
            raise ValueError(
                f"batches: expected batches(step, generator) to return a TensorDictBase, "
                f"got {type(batch).__name__}"
            )
        batch = batch.to(self.device)
        amp = self.config.amp == "bf16"
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=amp):
            loss, terms = runner(batch)
        if not loss.requires_grad:
            raise ValueError("loss_fn: the loss does not depend on any trainable parameter")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = self.config.grad_clip if self.config.grad_clip > 0 else math.inf
        grad_norm = torch.nn.utils.clip_grad_norm_(self.params, max_norm)
        if not torch.isfinite(grad_norm):
            raise FloatingPointError(
                f"step {self.step + 1}: gradient norm is {grad_norm.item()} "
                f"(loss {loss.item()}); lower lr or check the data"
            )
        self.optimizer.step()
        self.scheduler.step()
        if self.ema is not None:
            self.ema.update_parameters(self.model)
        return loss, terms, grad_norm

    def _save(self) -> str | None:
        rngs = distributed.gather_objects(rng_state(self.generator), self.info)
        if not self.info.is_main:
            return None
        trainer_state = {
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": rngs,
            "world_size": self.info.world_size,
            "ema_n_averaged": None if self.ema is None else self.ema.n_averaged.cpu(),
        }
        path = save_checkpoint(
            self.out_dir,
            self.step,
            model_state=self.model.state_dict(),
            ema_state=None if self.ema is None else self.ema.module.state_dict(),
            extra_state=self.extra_state,
            model_config=self.model_config,
            train_config=self.config.to_dict(),
            trainer_state=trainer_state,
            keep_last=self.config.keep_last,
        )
        return str(path)

    def _resume(self) -> None:
        state_dict, model_config, state = load_checkpoint(self.out_dir)
        path, saved = state["path"], state["train_config"]
        changed = [f for f in RESUME_FIELDS if saved.get(f) != getattr(self.config, f)]
        if changed:
            pairs = ", ".join(
                f"{f}: {saved.get(f)!r} -> {getattr(self.config, f)!r}" for f in changed
            )
            raise ValueError(f"config: differs from checkpoint {path} in {pairs}")
        if model_config != self.model_config:
            raise ValueError(
                f"model_config: differs from {path}/config.json ({model_config} saved, "
                f"{self.model_config} given)"
            )
        if state["world_size"] != self.info.world_size:
            raise ValueError(
                f"WORLD_SIZE: checkpoint {path} was written by {state['world_size']} ranks, "
                f"this run has {self.info.world_size}"
            )
        if state["step"] > self.config.steps:
            raise ValueError(
                f"steps: checkpoint {path} is at step {state['step']}, beyond steps={self.config.steps}"
            )
        load_weights(self.model, state_dict, Path(path) / MODEL)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if self.ema is not None:
            load_weights(self.ema.module, state["ema"], Path(path) / EMA)
            self.ema.n_averaged.copy_(state["ema_n_averaged"])
        set_rng_state(state["rng"][self.info.rank], self.generator)
        self.step = state["step"]
