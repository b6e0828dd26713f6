"""What builds a policy: :class:`PolicyConfig`, saved with every checkpoint as ``config.json``,
and the registry of policy families that build it (:data:`POLICY_FAMILIES`).

The core registers the ``recat`` family (encoder, memory, flow-matching decoder); the baselines
(:mod:`recat_rl.baselines`) register ``diffusion``.

Examples:
    >>> cfg = PolicyConfig(preset="tiny", memory="none")
    >>> cfg.build().memory is None
    True
    >>> PolicyConfig.from_dict({"memory": False}).memory  # config.json files before the kinds
    'none'
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from recat_rl.modules.memory import MEMORY_KINDS
from recat_rl.modules.policy import ChunkedPolicy, ReCATPolicy

# without a dataset to read them from: the PyBullet Panda tasks' (joint targets + gripper width)
DEFAULT_ACTION_DIM, DEFAULT_STATE_DIM, DEFAULT_CAMERAS = 8, 8, ("side", "wrist")


class DatasetShapes(Protocol):
    """What :meth:`PolicyConfig.for_data` reads of a dataset."""

    action_dim: int
    state_dim: int
    cameras: tuple[str, ...]


@dataclass(frozen=True)
class PolicyFamily:
    """A way to build a policy from a :class:`PolicyConfig`: ``build(config)``; ``memory_kinds``
    are the memory kinds it takes (``None``: every registered kind)."""

    build: Callable[[PolicyConfig], ChunkedPolicy]
    memory_kinds: tuple[str, ...] | None = None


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
        if self.policy not in POLICY_FAMILIES:
            raise ValueError(
                f"policy: unknown family {self.policy!r}; expected one of "
                f"{list(POLICY_FAMILIES)} (import recat_rl.baselines for the baselines')"
            )
        if self.memory not in MEMORY_KINDS:
            raise ValueError(
                f"memory: unknown kind {self.memory!r}; expected one of {list(MEMORY_KINDS)} "
                "(import recat_rl.baselines for the baselines')"
            )
        family = POLICY_FAMILIES[self.policy]
        if family.memory_kinds is not None and self.memory not in family.memory_kinds:
            raise ValueError(
                f"memory: policy={self.policy!r} takes one of {list(family.memory_kinds)}, got "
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

    def build(self) -> ChunkedPolicy:
        """The policy this configuration describes (untrained), built by its family; the
        policy keeps the configuration as ``policy.config``."""
        policy = POLICY_FAMILIES[self.policy].build(self)
        policy.config = self
        return policy

    def for_data(self, data: DatasetShapes) -> PolicyConfig:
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


def build_recat(config: PolicyConfig) -> ReCATPolicy:
    """The ``recat`` family: :meth:`ReCATPolicy.from_preset` with the configuration's fields."""
    enc = {} if config.image_size is None else {"image_size": config.image_size}
    if config.frame_encoder is not None:
        enc["pattern"] = config.frame_encoder
    options = dict(
        rule=config.memory_rule,
        num_blocks=config.memory_blocks,
        d_state=config.d_state,
        history_window=config.history_window,
        history_stride=config.history_stride,
        retrieval_capacity=config.retrieval_capacity,
        retrieval_every=config.retrieval_every,
    )
    dec = {}
    if config.memory != "none":
        dec = {"conditioning": config.conditioning, "memory_dropout": config.memory_dropout}
    policy = ReCATPolicy.from_preset(
        config.preset,
        action_dim=config.action_dim or DEFAULT_ACTION_DIM,
        cameras=DEFAULT_CAMERAS if config.cameras is None else config.cameras,
        state_dim=config.state_dim or DEFAULT_STATE_DIM,
        memory=config.memory,
        memory_options=options,
        encoder_options=enc,
        decoder_options=dec,
        execute=config.execute,
        num_steps=config.num_steps,
        decoder_steps=config.decoder_steps,
    )
    policy.normalizer.mode = config.normalization
    return policy


POLICY_FAMILIES: dict[str, PolicyFamily] = {"recat": PolicyFamily(build_recat)}
"""Every policy family by name; baselines add theirs with :func:`register_policy_family`."""


def register_policy_family(name: str, family: PolicyFamily) -> None:
    """Make ``PolicyConfig(policy=name)`` build with ``family``. A taken name with another family
    is a ``ValueError``; the same pair again is a no-op.

    Examples:
        >>> register_policy_family("recat", POLICY_FAMILIES["recat"])  # already there
        >>> register_policy_family("recat", PolicyFamily(build_recat))
        Traceback (most recent call last):
        ...
        ValueError: name: policy family 'recat' is taken; pick another name
    """
    if POLICY_FAMILIES.get(name, family) is not family:
        raise ValueError(f"name: policy family {name!r} is taken; pick another name")
    POLICY_FAMILIES[name] = family
