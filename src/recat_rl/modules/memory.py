"""``RecurrentMemory``: ReCAT's memory stack as one recurrent TensorDict module.

It reads the frame feature ``("recat", "z")`` and writes the readout ``("recat", "m")``; the
state of block ``i`` lives at ``("recat", "memory", "block<i>", <entry>)``. Everything a
:class:`~recat_rl.modules.memory_cell.MemoryCell` does (modes, ``is_init``, the primer) holds.

Presets (:data:`~recat_rl.modules.configuration.PRESETS`, :meth:`RecurrentMemory.from_preset`):

* ``"paper"``: 6 blocks of width 768; blocks 1, 2, 3, 5, 6 use ``rule`` (Mamba-2,
  ``d_state=128``, no FFN), block 4 is causal attention (over ``max_context=4096`` steps) with
  one FFN;
* ``"small"``: the same structure at width 128 (``d_state=32``) for CPU runs;
* ``"tiny"``: width 64 (``d_state=16``) for tests and the CPU demo.

Other rules than Mamba-2 are built at the parameter count of the Mamba-2 block they replace,
the paper's protocol for comparing update rules.

The attention KV cache is the costly part of the state to replay. :meth:`cache_keys` names it,
and :meth:`exclude_cache_transform` gives the replay-buffer transform that keeps it out of
storage; train on slices that start at true episode starts (whole episodes), sampled with
``SliceSampler(..., init_key=None)`` so that ``is_init`` is not set at every slice start; the
cell then starts them from zeros, and refuses a mid-episode slice whose cache is missing.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> memory = RecurrentMemory.from_preset("small")
    >>> td = TensorDict({("recat", "z"): torch.randn(2, 128),
    ...                  "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])
    >>> memory(td)["recat", "m"].shape
    torch.Size([2, 128])
    >>> ("recat", "memory", "block3", "k") in memory.cache_keys()
    True
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import ExcludeTransform

from recat_rl import keys
from recat_rl.modules.configuration import MemoryConfig, PolicyConfig
from recat_rl.modules.memory_cell import MemoryCell
from recat_rl.nn import count_parameters, match_width
from recat_rl.nn.mixers.stack import MemoryStack

ATTENTION_CACHE = ("k", "v", "length", "pos")


class RecurrentMemory(MemoryCell):
    """A :class:`MemoryStack` behind the ``MemoryCell`` TensorDict interface.

    Args:
        d_model: width of every block.
        layers: update rule per block (``"attention"`` for causal attention blocks).
        ffn: per block, whether it has an FFN (default: only attention blocks).
        options: per-rule mixer options, e.g. ``{"mamba2": {"d_state": 128}}``.
        in_key / out_key / state_key_prefix / is_init_key: as in :class:`MemoryCell`.

    The stack is the paper's: it reads no start token (``MemoryCell``'s ``start_token`` is off;
    its causal attention block sees where an episode starts).
    """

    def __init__(
        self,
        d_model: int,
        layers: Sequence[str],
        ffn: Sequence[bool] | None = None,
        options: Mapping[str, Mapping] | None = None,
        *,
        in_key: NestedKey = keys.Z,
        out_key: NestedKey = keys.M,
        state_key_prefix: Sequence[str] = keys.MEMORY,
        is_init_key: NestedKey = keys.IS_INIT,
    ) -> None:
        if ffn is None:
            ffn = [rule == "attention" for rule in layers]
        stack = MemoryStack(d_model, layers, ffn, options)
        super().__init__(
            stack,
            in_key=in_key,
            out_key=out_key,
            state_key_prefix=state_key_prefix,
            is_init_key=is_init_key,
            start_token=False,
        )

    @classmethod
    def from_config(
        cls,
        config: MemoryConfig,
        width: int,
        *,
        attention_block: int | None = 3,
        ffn_blocks: Sequence[int] | None = None,
        **kwargs,
    ) -> RecurrentMemory:
        """``config.num_blocks`` blocks of width ``width``: causal attention in block
        ``attention_block`` (``None``: none; ``config.num_heads`` heads over
        ``config.max_context`` steps), ``config.rule`` in the others (Mamba-2 with
        ``config.d_state`` / ``config.head_dim``; another rule at the parameter count of that
        Mamba-2 block); an FFN in the blocks ``ffn_blocks`` (default: the attention block).
        ``kwargs`` go to the constructor (keys).

        Examples:
            >>> cfg = PolicyConfig(preset="tiny", memory=MemoryConfig(num_blocks=2)).memory
            >>> RecurrentMemory.from_config(cfg, 64, attention_block=1).mixer.layers
            ('mamba2', 'attention')
        """
        num_blocks, rule = config.num_blocks, config.rule
        if attention_block is not None and not 0 <= attention_block < num_blocks:
            raise ValueError(
                f"attention_block: expected in [0, {num_blocks}), got {attention_block}"
            )
        mamba2 = dict(d_state=config.d_state, head_dim=config.head_dim)
        attention = dict(num_heads=config.num_heads, max_context=config.max_context)
        options = {"mamba2": mamba2, "attention": attention}
        if rule not in ("mamba2", "attention"):
            budget = count_parameters(MemoryStack(width, ["mamba2"], options=options).mixers[0])
            same_layout = mamba2 if rule == "mamba3" else {}  # Mamba-3 keeps d_state, head_dim
            options[rule] = match_width(rule, width, budget, **same_layout)
        layers = ["attention" if i == attention_block else rule for i in range(num_blocks)]
        if ffn_blocks is None:
            ffn_blocks = () if attention_block is None else (attention_block,)
        if any(not 0 <= i < num_blocks for i in ffn_blocks):
            raise ValueError(f"ffn_blocks: expected indices in [0, {num_blocks}), got {ffn_blocks}")
        ffn = [i in ffn_blocks for i in range(num_blocks)]
        return cls(width, layers, ffn, options=options, **kwargs)

    @classmethod
    def from_preset(cls, name: str = "paper", **options) -> RecurrentMemory:
        """:meth:`from_config` of ``PRESETS[name]``'s memory and width; ``options``: fields of
        :class:`MemoryConfig` or of :meth:`from_config` (``attention_block``, ``ffn_blocks``)."""
        blocks = {k: options.pop(k) for k in ("attention_block", "ffn_blocks") if k in options}
        cfg = PolicyConfig(preset=name, memory=MemoryConfig(**options))
        return cls.from_config(cfg.memory, cfg.encoder.width, **blocks)

    def cache_keys(self, *, include_next: bool = True) -> list[tuple[str, ...]]:
        """The state keys of every attention block's KV cache (and their ``"next"`` twins)."""
        return [
            k
            for k in self.state_keys(include_next=include_next)
            if k[-1] in ATTENTION_CACHE
            and self.mixer.layers[int(k[-2].removeprefix("block"))] == "attention"
        ]

    def exclude_cache_transform(self) -> ExcludeTransform:
        """A transform that drops the KV cache: the collector's ``postproc`` (or apply it to a
        batch before ``replay_buffer.extend``) so the cache never reaches storage."""
        return ExcludeTransform(*self.cache_keys())


@dataclass(frozen=True)
class MemoryKind:
    """How :func:`build_memory` makes one memory kind: ``build(config, width)`` returns the
    recurrent TensorDict module (or ``None``: no memory) from a :class:`MemoryConfig`.

    ``uses``: the swept options (:data:`SWEPT_OPTIONS`) the kind reads; a configuration that
    sets one it does not read to other than the preset's value is refused, so that a sweep
    value is never silently ignored.
    """

    build: Callable[[MemoryConfig, int], TensorDictModuleBase | None]
    uses: frozenset[str] = frozenset()


SWEPT_OPTIONS = ("rule", "num_blocks", "d_state")
"""The options of the paper's memory sweeps: a kind that does not use one refuses a value other
than the preset's (the window and store sizes of the baselines may be set for every kind)."""


def stack_memory(rule: str | None, attention: bool) -> Callable[..., RecurrentMemory]:
    """The builder of a :class:`RecurrentMemory` kind: ``num_blocks`` blocks of ``rule`` (the
    configuration's ``rule`` when ``None``), an FFN in block ``num_blocks // 2``, which is causal
    attention when ``attention``; a fixed ``rule`` is built at the parameter count of the
    Mamba-2 block."""

    def build(config: MemoryConfig, width: int) -> RecurrentMemory:
        middle = config.num_blocks // 2
        return RecurrentMemory.from_config(
            config if rule is None else dataclasses.replace(config, rule=rule),
            width,
            attention_block=middle if attention else None,
            ffn_blocks=(middle,),
        )

    return build


MEMORY_KINDS: dict[str, MemoryKind] = {
    "recat": MemoryKind(stack_memory(None, True), frozenset({"rule", "num_blocks", "d_state"})),
    "recurrent_only": MemoryKind(
        stack_memory(None, False), frozenset({"rule", "num_blocks", "d_state"})
    ),
    "attention_only": MemoryKind(
        stack_memory("attention", False), frozenset({"num_blocks", "d_state"})
    ),
    "none": MemoryKind(lambda config, width: None),
}
"""Every memory kind by name. Baselines add theirs with :func:`register_memory_kind`
(``import recat_rl.baselines`` adds ``lstm``, ``gru``, ``short_history``, ``gated_retrieval``)."""


def register_memory_kind(name: str, kind: MemoryKind) -> None:
    """Make ``build_memory`` (and ``memory.kind=name`` in a policy configuration) build
    ``kind``. A taken name with another kind is a ``ValueError``; the same pair again a no-op.

    Examples:
        >>> register_memory_kind("none", MEMORY_KINDS["none"])  # already there
        >>> register_memory_kind("recat", MEMORY_KINDS["none"])
        Traceback (most recent call last):
        ...
        ValueError: name: memory kind 'recat' is taken; pick another name
    """
    unknown = sorted(kind.uses - set(SWEPT_OPTIONS))
    if unknown:
        raise ValueError(f"uses: unknown options {unknown}; expected some of {list(SWEPT_OPTIONS)}")
    if MEMORY_KINDS.get(name, kind) is not kind:
        raise ValueError(f"name: memory kind {name!r} is taken; pick another name")
    MEMORY_KINDS[name] = kind


def build_memory(config: MemoryConfig, width: int) -> TensorDictModuleBase | None:
    """The memory of each method of the paper's comparisons, one name each
    (``config.kind`` in ``MEMORY_KINDS``), at the model width ``width``.

    Every :class:`RecurrentMemory` kind has ``num_blocks`` blocks and an FFN in block
    ``a = num_blocks // 2`` (the paper's block 4 of 6), where ``"recat"`` has its causal
    attention block:

    * ``"recat"``: ``rule`` in every block but ``a``, causal attention in ``a`` (the paper);
    * ``"recurrent_only"``: ``rule`` in every block (no attention);
    * ``"attention_only"``: causal attention in every block (not parameter-matched: an
      attention block is smaller than a Mamba-2 block);
    * ``"none"``: ``None`` (the decoder sees only ``z``);
    * the baselines' kinds (:mod:`recat_rl.baselines`): ``"lstm"`` / ``"gru"`` stacks,
      ``"short_history"`` and ``"gated_retrieval"``.

    Examples:
        >>> from recat_rl.modules.configuration import PolicyConfig
        >>> cfg = PolicyConfig(preset="tiny", memory=MemoryConfig("recurrent_only", num_blocks=2))
        >>> build_memory(cfg.memory, 64).mixer.layers
        ('mamba2', 'mamba2')
    """
    if config.kind not in MEMORY_KINDS:
        raise ValueError(
            f"memory.kind: unknown {config.kind!r}; expected one of {list(MEMORY_KINDS)}"
        )
    return MEMORY_KINDS[config.kind].build(config, width)
