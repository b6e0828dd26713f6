"""The paper's comparison methods, outside the core: importing this package registers them.

* memory mixers ``lstm`` / ``gru`` (:mod:`.rnn`) into :data:`recat_rl.nn.MIXERS`;
* memory kinds ``lstm`` / ``gru`` (a stack of them), ``short_history`` (:mod:`.history`) and
  ``gated_retrieval`` (:mod:`.retrieval`) into :data:`recat_rl.modules.memory.MEMORY_KINDS`;
* the policy family ``diffusion``: Diffusion Policy (:mod:`.diffusion_policy`: its ResNet-18,
  1-D U-Net and DDIM decoder) into :data:`recat_rl.modules.configuration.POLICY_FAMILIES`.

The core (``ops``, ``nn``, ``modules``) names none of them; the layers above it (training,
evaluation, the CLI) import this package, so every name is there when a configuration asks.

Examples:
    >>> import recat_rl.baselines
    >>> from recat_rl.modules.memory import MEMORY_KINDS, build_memory
    >>> {"lstm", "short_history", "gated_retrieval"} <= set(MEMORY_KINDS)
    True
    >>> from recat_rl.modules.configuration import MemoryConfig
    >>> build_memory(MemoryConfig("short_history", history_window=4), 64).out_keys[0]
    ('recat', 'history', 'features')
"""

from __future__ import annotations

import dataclasses

from recat_rl.baselines.diffusion_policy.config import diffusion_preset
from recat_rl.baselines.diffusion_policy.policy import DiffusionPolicy
from recat_rl.baselines.history import ShortHistory
from recat_rl.baselines.retrieval.memory import GatedRetrievalMemory
from recat_rl.modules.configuration import (
    DEFAULT_ACTION_DIM,
    DEFAULT_CAMERAS,
    DEFAULT_STATE_DIM,
    MemoryConfig,
    PolicyConfig,
    PolicyFamily,
    register_policy_family,
)
from recat_rl.modules.memory import MemoryKind, register_memory_kind, stack_memory
from recat_rl.nn import register_mixer


def _short_history(config: MemoryConfig, width: int) -> ShortHistory:
    return ShortHistory(width, config.history_window, config.history_stride)


def _gated_retrieval(config: MemoryConfig, width: int) -> GatedRetrievalMemory:
    return GatedRetrievalMemory(
        width, config.retrieval_capacity, config.retrieval_every, num_heads=config.num_heads
    )


def build_diffusion(config: PolicyConfig) -> DiffusionPolicy:
    """The ``diffusion`` family: DP (memory kind ``none``) or DP-H (``short_history``), sized by
    ``DIFFUSION_PRESETS[config.preset]`` at ``config.encoder.image_size``."""
    history = None
    if config.memory.kind == "short_history":
        history = {"window": config.memory.history_window, "stride": config.memory.history_stride}
    dp = dataclasses.replace(
        diffusion_preset(config.preset or "paper"),
        image_size=config.encoder.image_size,
        decoder_steps=config.decoder.decoder_steps,
    )
    return DiffusionPolicy.from_config(
        dp,
        action_dim=config.action_dim or DEFAULT_ACTION_DIM,
        cameras=DEFAULT_CAMERAS if config.cameras is None else config.cameras,
        state_dim=config.state_dim or DEFAULT_STATE_DIM,
        history=history,
    )


register_mixer("lstm", "recat_rl.baselines.rnn:LSTMMixer")
register_mixer("gru", "recat_rl.baselines.rnn:GRUMixer")
for _rule in ("lstm", "gru"):
    register_memory_kind(
        _rule, MemoryKind(stack_memory(_rule, False), frozenset({"num_blocks", "d_state"}))
    )
register_memory_kind("short_history", MemoryKind(_short_history))
register_memory_kind("gated_retrieval", MemoryKind(_gated_retrieval))

register_policy_family(
    "diffusion", PolicyFamily(build_diffusion, memory_kinds=("none", "short_history"))
)

__all__ = ["DiffusionPolicy", "GatedRetrievalMemory", "ShortHistory", "build_diffusion"]
