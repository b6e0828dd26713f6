"""Imitation of demonstrations with the flow-matching loss: the glue between datasets,
``ReCATPolicy`` and the generic :class:`~recat_rl.training.trainer.Trainer`.

* :class:`PolicyConfig` rebuilds a policy; it is saved as the checkpoint's ``config.json``.
* :class:`EpisodeBatches` draws ``[B, T]`` batches of whole episodes (padded to the longest,
  with a ``"mask"`` of valid steps) from a dataset folder of ``recat-rl collect``; the memory
  then runs over each episode as one causal scan.
* :func:`train` runs a whole imitation run; :func:`load_policy` rebuilds a trained policy from a
  checkpoint (EMA weights when present).

Examples:
    >>> cfg = PolicyConfig(preset="small", memory=False)
    >>> cfg.build().memory is None
    True
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import NonTensorStack, TensorDictBase, pad_sequence

from recat_rl import keys
from recat_rl.data.dataset import EPISODE_KEY, dataset_stats
from recat_rl.data.episodes import merged_storage
from recat_rl.modules.policy import ReCATPolicy
from recat_rl.training.checkpoint import load_checkpoint, write_json_atomic
from recat_rl.training.config import TrainConfig
from recat_rl.training.trainer import Trainer


@dataclass(frozen=True)
class PolicyConfig:
    """What builds a :class:`ReCATPolicy` (saved with every checkpoint)."""

    preset: str = "small"
    """``tiny`` (tests, CPU demo), ``small`` (CPU-sized) or ``paper``"""
    memory: bool = True
    """with the recurrent memory (False: the memoryless baseline)"""
    memory_rule: str = "mamba2"
    """update rule of the recurrent memory blocks (parameters matched to Mamba-2)"""
    conditioning: str = "cross_attention"
    """how m enters the decoder: cross_attention, late_fusion, adaln, scale, gate"""
    action_dim: int = 8
    state_dim: int = 8
    cameras: tuple[str, ...] = ("side", "wrist")
    image_size: int | None = None
    """camera resolution (default: the preset's)"""
    execute: int = 4
    """k: actions executed per chunk"""
    num_steps: int = 4
    """N: Euler steps of the flow"""
    decoder_steps: int | None = 32
    """chunks per episode in each loss (None: every step)"""
    normalization: str = "mean_std"
    """action normalization: mean_std, min_max or quantile"""

    def build(self) -> ReCATPolicy:
        enc = {} if self.image_size is None else {"image_size": self.image_size}
        mem = {"rule": self.memory_rule} if self.memory else False
        dec = {"conditioning": self.conditioning} if self.memory else {}
        policy = ReCATPolicy.from_preset(
            self.preset,
            action_dim=self.action_dim,
            cameras=self.cameras,
            state_dim=self.state_dim,
            memory=mem,
            encoder_options=enc,
            decoder_options=dec,
            execute=self.execute,
            num_steps=self.num_steps,
            decoder_steps=self.decoder_steps,
        )
        policy.normalizer.mode = self.normalization
        return policy

    def to_dict(self) -> dict:
        """JSON-ready (tuples as lists), as saved in ``config.json``."""
        return {**dataclasses.asdict(self), "cameras": list(self.cameras)}

    @classmethod
    def from_dict(cls, data: dict) -> PolicyConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"policy config: unknown fields {unknown}; expected {sorted(known)}")
        data = dict(data)
        data["cameras"] = tuple(data.get("cameras", cls.cameras))
        return cls(**data)


class EpisodeBatches:
    """``(step, generator) -> [B, T_max]`` batches of whole episodes from a dataset folder.

    Episodes are padded at the end to the longest one drawn; ``"mask"`` is True on real steps.
    """

    def __init__(self, path: str | os.PathLike, batch_size: int) -> None:
        storage = merged_storage(path)
        data = storage[: len(storage)]
        episode = data.get(EPISODE_KEY)
        if episode.numel() == 0:
            raise ValueError(f"path: the dataset {path} holds no steps")
        bounds = torch.nonzero(torch.diff(episode, prepend=episode[:1] - 1)).flatten().tolist()
        self.spans = list(zip(bounds, [*bounds[1:], episode.numel()], strict=True))
        self.data, self.batch_size = data, batch_size

    def __len__(self) -> int:
        return len(self.spans)

    @property
    def action_dim(self) -> int:
        return self.data.get(keys.ACTION).shape[-1]

    def __call__(self, step: int, generator: torch.Generator) -> TensorDictBase:
        picks = torch.randint(len(self.spans), (self.batch_size,), generator=generator).tolist()
        episodes = [self.data[slice(*self.spans[i])] for i in picks]
        texts = [ep[0].get(keys.INSTRUCTION) for ep in episodes]
        tensors = [ep.exclude(keys.INSTRUCTION, "next").to_tensordict() for ep in episodes]
        batch = pad_sequence(tensors, pad_dim=0, return_mask=True)
        mask = batch.pop("masks")
        batch["mask"] = mask.get(keys.ACTION).reshape(batch.shape)
        T = batch.shape[1]
        batch[keys.INSTRUCTION] = NonTensorStack.from_list([[t] * T for t in texts])
        return batch


@dataclass(frozen=True)
class ImitationConfig:
    """``recat-rl train``: imitation of a demonstration dataset."""

    data: str = "demos/count"
    """dataset folder written by ``recat-rl collect``"""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=lambda: TrainConfig(batch_size=4))
    resume: bool = False
    """continue the latest checkpoint of train.out_dir"""


def train(config: ImitationConfig) -> dict:
    """Run (or resume) one imitation run; returns the trainer's summary."""
    batches = EpisodeBatches(config.data, config.train.batch_size)
    if batches.action_dim != config.policy.action_dim:
        raise ValueError(
            f"data: the dataset's actions have dimension {batches.action_dim}, the policy expects "
            f"action_dim={config.policy.action_dim}"
        )
    policy = config.policy.build()
    policy.set_normalization(dataset_stats(config.data)[keys.ACTION])
    out = Path(config.train.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "run_config.json", _jsonable(dataclasses.asdict(config)))
    trainer = Trainer(
        policy, policy.loss, batches, config.train, model_config=config.policy.to_dict()
    )
    return trainer.fit(resume=config.resume)


def load_policy(path: str | os.PathLike, *, ema: bool = True) -> ReCATPolicy:
    """Rebuild the policy of a checkpoint (a step folder or a run folder)."""
    ckpt = load_checkpoint(path)
    policy = PolicyConfig.from_dict(ckpt.config).build()
    state = ckpt.trainer_state.get("ema") if ema else None
    policy.load_state_dict(state if state is not None else ckpt.state_dict)
    return policy.eval()


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=str))
