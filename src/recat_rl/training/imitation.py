"""Imitation of demonstrations with the flow-matching loss: the glue between datasets,
``ReCATPolicy`` and the generic :class:`~recat_rl.training.trainer.Trainer`.

* :class:`PolicyConfig` rebuilds a policy; it is saved as the checkpoint's ``config.json``.
* :class:`EpisodeBatches` draws ``[B, T]`` batches of whole episodes (padded to the longest,
  with a ``"mask"`` of valid steps) from a dataset folder of ``recat-rl collect``; the memory
  then runs over each episode as one causal scan.
* :func:`train` runs a whole imitation run; :func:`load_policy` rebuilds a trained policy from a
  checkpoint (EMA weights when present).

Examples:
    >>> cfg = PolicyConfig(preset="tiny", memory="none")
    >>> cfg.build().memory is None
    True
    >>> PolicyConfig.from_dict({"memory": False}).memory  # config.json files before the kinds
    'none'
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
from recat_rl.logs import quiet_torchrl
from recat_rl.modules.diffusion_policy import DiffusionPolicy
from recat_rl.modules.memory import MEMORY_KINDS
from recat_rl.modules.policy import ReCATPolicy
from recat_rl.training.checkpoint import load_checkpoint, write_json_atomic
from recat_rl.training.config import TrainConfig
from recat_rl.training.rng import seed_all
from recat_rl.training.trainer import Trainer

POLICIES = ("recat", "diffusion")
# without a dataset to read them from: the PyBullet Panda tasks' (joint targets + gripper width)
DEFAULT_ACTION_DIM, DEFAULT_STATE_DIM, DEFAULT_CAMERAS = 8, 8, ("side", "wrist")


def check_policy_fields(config: PolicyConfig) -> None:
    """Refuse degenerate field values of a :class:`PolicyConfig` (``ValueError`` naming the
    field): counts and sizes must be positive ints (or ``None`` where optional),
    ``memory_dropout`` in ``[0, 1)``, ``cameras`` a tuple of distinct names (not a string).

    Examples:
        >>> PolicyConfig(cameras="side")
        Traceback (most recent call last):
        ...
        ValueError: cameras: expected a tuple of camera names, got the string 'side' (write ('side',))
        >>> PolicyConfig(d_state=0)
        Traceback (most recent call last):
        ...
        ValueError: d_state: expected a positive int or None, got 0
    """
    optional = ("d_state", "action_dim", "state_dim", "image_size", "decoder_steps")
    required = ("memory_blocks", "history_window", "history_stride", "retrieval_capacity")
    for name in (*optional, *required, "retrieval_every", "execute", "num_steps"):
        value = getattr(config, name)
        if value is None and name in optional:
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            hint = " or None" if name in optional else ""
            raise ValueError(f"{name}: expected a positive int{hint}, got {value!r}")
    dropout = config.memory_dropout
    if isinstance(dropout, bool) or not isinstance(dropout, (int, float)) or not 0 <= dropout < 1:
        raise ValueError(f"memory_dropout: expected a float in [0, 1), got {dropout!r}")
    cameras = config.cameras
    if isinstance(cameras, str):
        raise ValueError(
            f"cameras: expected a tuple of camera names, got the string {cameras!r} "
            f"(write ({cameras!r},))"
        )
    if cameras is not None and (
        not all(isinstance(c, str) and c for c in cameras) or len(set(cameras)) != len(cameras)
    ):
        raise ValueError(f"cameras: expected distinct non-empty names, got {cameras!r}")


@dataclass(frozen=True)
class PolicyConfig:
    """What builds a :class:`ReCATPolicy` (saved with every checkpoint).

    Every baseline and sweep of the paper's comparisons is one field away (named sets of
    overrides: :data:`recat_rl.training.methods.METHODS`). ``memory`` also takes ``True`` /
    ``False`` (``"recat"`` / ``"none"``), as older code and ``config.json`` files give it.
    """

    policy: str = "recat"
    """the policy family: recat (encoder, memory, flow-matching decoder) or diffusion (Chi et al.'s
    Diffusion Policy; memory none = DP, short_history = DP-H; it keeps its own k = 8, 10 DDIM
    steps and min_max normalization, so execute / num_steps / normalization apply to recat)"""
    preset: str = "small"
    """``tiny`` (tests, CPU demo), ``small`` (CPU-sized) or ``paper``"""
    memory: str = "recat"
    """memory kind: recat, none, lstm, gru, attention_only, recurrent_only, short_history,
    gated_retrieval (see recat_rl.modules.memory.build_memory)"""
    memory_rule: str = "mamba2"
    """update rule of the recurrent blocks of recat / recurrent_only (parameters matched to
    Mamba-2): mamba2, mamba3, gated_deltanet, gated_deltanet2"""
    memory_blocks: int = 6
    """memory depth (the paper's sweep: 2 vs 6); the attention block is block memory_blocks // 2"""
    d_state: int | None = None
    """Mamba-2 state width (the paper's sweep: 32, 64, 128, 256; default: the preset's)"""
    conditioning: str = "cross_attention"
    """how m enters the decoder: cross_attention, late_fusion, adaln, scale, gate"""
    memory_dropout: float = 0.0
    """probability of zeroing m per training sample (the paper's memory-dropout variant)"""
    frame_encoder: str | None = None
    """frame-encoder mixer pattern: hybrid, transformer or ssm (default: the preset's hybrid)"""
    history_window: int = 8
    """short_history: frames in the window (the current one included)"""
    history_stride: int = 10
    """short_history: control steps between two frames of the window"""
    retrieval_capacity: int = 32
    """gated_retrieval: slots of the FIFO store of past features"""
    retrieval_every: int = 10
    """gated_retrieval: write z to the store every this many steps"""
    action_dim: int | None = None
    """action dimension (default: the dataset's in training, else 8, the PyBullet Panda's)"""
    state_dim: int | None = None
    """proprioception dimension (default: the dataset's, else 8)"""
    cameras: tuple[str, ...] | None = None
    """camera names (default: the dataset's, else side and wrist)"""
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

    def __post_init__(self) -> None:
        if isinstance(self.memory, bool):  # the field was a bool before the memory kinds
            object.__setattr__(self, "memory", "recat" if self.memory else "none")
        check_policy_fields(self)
        if self.policy not in POLICIES:
            raise ValueError(f"policy: unknown {self.policy!r}; expected one of {list(POLICIES)}")
        if self.memory not in MEMORY_KINDS:
            raise ValueError(
                f"memory: unknown kind {self.memory!r}; expected one of {list(MEMORY_KINDS)}"
            )
        if self.policy == "diffusion" and self.memory not in ("none", "short_history"):
            raise ValueError(
                "memory: policy='diffusion' takes 'none' (DP) or 'short_history' (DP-H), got "
                f"{self.memory!r}"
            )
        if self.memory == "none" and (
            self.conditioning != "cross_attention" or self.memory_dropout
        ):
            raise ValueError(
                "conditioning / memory_dropout: memory='none' has no memory path; expected the "
                f"defaults, got conditioning={self.conditioning!r}, "
                f"memory_dropout={self.memory_dropout}"
            )

    def build(self) -> ReCATPolicy | DiffusionPolicy:
        if self.policy == "diffusion":
            return self._build_diffusion()
        enc = {} if self.image_size is None else {"image_size": self.image_size}
        if self.frame_encoder is not None:
            enc["pattern"] = self.frame_encoder
        options = dict(
            rule=self.memory_rule,
            num_blocks=self.memory_blocks,
            d_state=self.d_state,
            history_window=self.history_window,
            history_stride=self.history_stride,
            retrieval_capacity=self.retrieval_capacity,
            retrieval_every=self.retrieval_every,
        )
        dec = {}
        if self.memory != "none":
            dec = {"conditioning": self.conditioning, "memory_dropout": self.memory_dropout}
        policy = ReCATPolicy.from_preset(
            self.preset,
            action_dim=self.action_dim or DEFAULT_ACTION_DIM,
            cameras=DEFAULT_CAMERAS if self.cameras is None else self.cameras,
            state_dim=self.state_dim or DEFAULT_STATE_DIM,
            memory=self.memory,
            memory_options=options,
            encoder_options=enc,
            decoder_options=dec,
            execute=self.execute,
            num_steps=self.num_steps,
            decoder_steps=self.decoder_steps,
        )
        policy.normalizer.mode = self.normalization
        return policy

    def _build_diffusion(self) -> DiffusionPolicy:
        history = None
        if self.memory == "short_history":
            history = {"window": self.history_window, "stride": self.history_stride}
        return DiffusionPolicy.from_preset(
            self.preset,
            action_dim=self.action_dim or DEFAULT_ACTION_DIM,
            cameras=DEFAULT_CAMERAS if self.cameras is None else self.cameras,
            state_dim=self.state_dim or DEFAULT_STATE_DIM,
            history=history,
            encoder_options={} if self.image_size is None else {"image_size": self.image_size},
            decoder_steps=self.decoder_steps,
        )

    def for_data(self, data: EpisodeBatches) -> PolicyConfig:
        """This configuration with the dimensions and cameras a dataset has filled in where
        they are unset; a set one that the dataset contradicts is a ``ValueError``."""
        found = {"action_dim": data.action_dim, "state_dim": data.state_dim}
        for name, value in found.items():
            given = getattr(self, name)
            if given is not None and given != value:
                raise ValueError(
                    f"data: the dataset's {name.split('_')[0]}s have dimension {value}, the "
                    f"policy expects {name}={given}"
                )
        missing = sorted(set(self.cameras or ()) - set(data.cameras))
        if missing:
            raise ValueError(
                f"cameras: {missing} are not in the dataset; it has cameras {list(data.cameras)}"
            )
        cameras = data.cameras if self.cameras is None else self.cameras
        return dataclasses.replace(self, **found, cameras=cameras)

    def to_dict(self) -> dict:
        """JSON-ready (tuples as lists), as saved in ``config.json``."""
        cameras = None if self.cameras is None else list(self.cameras)
        return {**dataclasses.asdict(self), "cameras": cameras}

    @classmethod
    def from_dict(cls, data: dict) -> PolicyConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"policy config: unknown fields {unknown}; expected {sorted(known)}")
        data = dict(data)
        if data.get("cameras") is not None:
            data["cameras"] = tuple(data["cameras"])
        if isinstance(data.get("memory"), bool):  # config.json written before the memory kinds
            data["memory"] = "recat" if data["memory"] else "none"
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

    @property
    def state_dim(self) -> int:
        return self.data.get(keys.STATE).shape[-1]

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names, in the dataset's order (none for state observations)."""
        images = self.data.get(keys.IMAGE, None)
        return () if images is None else tuple(images.keys())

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
    allow_other_data: bool = False
    """with resume: continue on a dataset other than the run's (another task or manifest)"""


def train(config: ImitationConfig) -> dict:
    """Run (or resume) one imitation run; returns the trainer's summary.

    Every random stream is seeded from ``config.train.seed`` before the policy is built, so the
    initial weights, the batches, the chunk targets and the flow noise are functions of the seed:
    with one thread, two runs of the same config give bit-identical weights (several threads
    may reorder float reductions; see ``tests/test_reproducibility.py``). TorchRL's INFO lines
    (one per storage it writes, e.g. when the dataset's merged buffer is rebuilt) are held back
    during the run so that they do not break the progress bar.
    """
    with quiet_torchrl():
        batches = EpisodeBatches(config.data, config.train.batch_size)
        policy_config = config.policy.for_data(batches)
        seed_all(config.train.seed)  # the initial weights are a function of the seed alone
        policy = policy_config.build()
        policy.set_normalization(dataset_stats(config.data)[keys.ACTION])
        out = Path(config.train.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        resolved = dataclasses.replace(config, policy=policy_config)
        write_json_atomic(out / "run_config.json", _jsonable(dataclasses.asdict(resolved)))
        trainer = Trainer(
            policy, policy.loss, batches, config.train, model_config=policy_config.to_dict()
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
