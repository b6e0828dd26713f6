"""``RecurrentMemory``: ReCAT's memory stack as one recurrent TensorDict module.

It reads the frame feature ``("recat", "z")`` and writes the readout ``("recat", "m")``; the
state of block ``i`` lives at ``("recat", "memory", "block<i>", <entry>)``. Everything a
:class:`~recat_rl.modules.memory_cell.MemoryCell` does (modes, ``is_init``, the primer) holds.

Presets (:meth:`RecurrentMemory.from_preset`):

* ``"paper"``: 6 blocks of width 768; blocks 1, 2, 3, 5, 6 use ``rule`` (Mamba-2,
  ``d_state=128``, no FFN), block 4 is causal attention with one FFN;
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

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import ExcludeTransform

from recat_rl import keys
from recat_rl.modules.memory_cell import MemoryCell
from recat_rl.nn import count_parameters, match_width
from recat_rl.nn.mixers.stack import MemoryStack

PRESETS: dict[str, dict] = {
    "paper": dict(
        d_model=768,
        mamba2=dict(d_state=128, head_dim=64),
        attention=dict(num_heads=12, max_context=4096),
    ),
    "small": dict(
        d_model=128,
        mamba2=dict(d_state=32, head_dim=32),
        attention=dict(num_heads=4, max_context=1024),
    ),
    "tiny": dict(
        d_model=64,
        mamba2=dict(d_state=16, head_dim=16),
        attention=dict(num_heads=2, max_context=1024),
    ),
}
ATTENTION_CACHE = ("k", "v", "length", "pos")


class RecurrentMemory(MemoryCell):
    """A :class:`MemoryStack` behind the ``MemoryCell`` TensorDict interface.

    Args:
        d_model: width of every block.
        layers: update rule per block (``"attention"`` for causal attention blocks).
        ffn: per block, whether it has an FFN (default: only attention blocks).
        options: per-rule mixer options, e.g. ``{"mamba2": {"d_state": 128}}``.
        in_key / out_key / state_key_prefix / is_init_key: as in :class:`MemoryCell`.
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
        )

    @classmethod
    def from_preset(
        cls,
        name: str = "paper",
        *,
        rule: str = "mamba2",
        num_blocks: int = 6,
        attention_block: int | None = 3,
        d_state: int | None = None,
        max_context: int | None = None,
        ffn_blocks: Sequence[int] | None = None,
        **kwargs,
    ) -> RecurrentMemory:
        """The paper's memory (``"paper"``) or its CPU-sized twin (``"small"``).

        Args:
            rule: the recurrent rule of the non-attention blocks (parameters matched to Mamba-2).
            num_blocks: depth (the paper's capacity sweep uses 2 and 6).
            attention_block: 0-based index of the causal attention block, ``None`` for none.
            d_state: Mamba-2 state width (the paper's sweep: 32, 64, 128, 256).
            max_context: KV-cache length of the attention block.
            ffn_blocks: 0-based indices of the blocks with an FFN (default: the attention block,
                if any; give it to keep the FFN where the attention block was, or to have none).
        """
        if name not in PRESETS:
            raise ValueError(f"name: unknown preset {name!r}; expected one of {sorted(PRESETS)}")
        if attention_block is not None and not 0 <= attention_block < num_blocks:
            raise ValueError(
                f"attention_block: expected in [0, {num_blocks}), got {attention_block}"
            )
        p = PRESETS[name]
        d_model = p["d_model"]
        mamba2 = dict(p["mamba2"], **({"d_state": d_state} if d_state else {}))
        attention = dict(p["attention"], **({"max_context": max_context} if max_context else {}))
        options = {"mamba2": mamba2, "attention": attention}
        if rule not in ("mamba2", "attention"):
            budget = count_parameters(MemoryStack(d_model, ["mamba2"], options=options).mixers[0])
            same_layout = mamba2 if rule == "mamba3" else {}  # Mamba-3 keeps d_state, head_dim
            options[rule] = match_width(rule, d_model, budget, **same_layout)
        layers = ["attention" if i == attention_block else rule for i in range(num_blocks)]
        if ffn_blocks is None:
            ffn_blocks = () if attention_block is None else (attention_block,)
        if any(not 0 <= i < num_blocks for i in ffn_blocks):
            raise ValueError(f"ffn_blocks: expected indices in [0, {num_blocks}), got {ffn_blocks}")
        ffn = [i in ffn_blocks for i in range(num_blocks)]
        return cls(d_model, layers, ffn, options=options, **kwargs)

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
    """How :func:`build_memory` makes one memory kind.

    ``build(preset, width, **options)`` returns the recurrent TensorDict module (or ``None``:
    no memory); it receives only the ``options`` named in ``uses``. A swept option
    (:data:`SWEPT_OPTIONS`) that a kind does not use must keep its default, so that a sweep
    value is never silently ignored.
    """

    build: Callable[..., TensorDictModuleBase | None]
    uses: frozenset[str] = frozenset()


MEMORY_OPTIONS: dict[str, object] = {
    "rule": "mamba2",
    "num_blocks": 6,
    "d_state": None,
    "history_window": 8,
    "history_stride": 10,
    "retrieval_capacity": 32,
    "retrieval_every": 10,
}
"""Every option of :func:`build_memory` with its default."""

SWEPT_OPTIONS = ("rule", "num_blocks", "d_state")
"""The options of the paper's memory sweeps: a kind that does not use one refuses a value other
than its default (the window and store sizes of the baselines may be set for every kind)."""


def stack_memory(rule: str | None, attention: bool) -> Callable[..., RecurrentMemory]:
    """The builder of a :class:`RecurrentMemory` kind: ``num_blocks`` blocks of ``rule`` (the
    ``rule`` option when ``None``), an FFN in block ``num_blocks // 2``, which is causal attention
    when ``attention``; a fixed ``rule`` is built at the parameter count of the Mamba-2 block."""

    def build(preset: str, width: int, *, num_blocks: int, d_state: int | None, **chosen):
        middle = num_blocks // 2
        return RecurrentMemory.from_preset(
            preset,
            rule=chosen.get("rule", rule),
            attention_block=middle if attention else None,
            num_blocks=num_blocks,
            d_state=d_state,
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
    "none": MemoryKind(lambda preset, width: None),
}
"""Every memory kind by name. Baselines add theirs with :func:`register_memory_kind`
(``import recat_rl.baselines`` adds ``lstm``, ``gru``, ``short_history``, ``gated_retrieval``)."""


def register_memory_kind(name: str, kind: MemoryKind) -> None:
    """Make ``build_memory(name, ...)`` (and ``memory=name`` in a policy configuration) build
    ``kind``. A taken name with another kind is a ``ValueError``; the same pair again a no-op.

    Examples:
        >>> register_memory_kind("none", MEMORY_KINDS["none"])  # already there
        >>> register_memory_kind("recat", MEMORY_KINDS["none"])
        Traceback (most recent call last):
        ...
        ValueError: name: memory kind 'recat' is taken; pick another name
    """
    unknown = sorted(kind.uses - set(MEMORY_OPTIONS))
    if unknown:
        raise ValueError(
            f"uses: unknown options {unknown}; expected some of {list(MEMORY_OPTIONS)}"
        )
    if MEMORY_KINDS.get(name, kind) is not kind:
        raise ValueError(f"name: memory kind {name!r} is taken; pick another name")
    MEMORY_KINDS[name] = kind


def build_memory(kind: str, preset: str, width: int, **options) -> TensorDictModuleBase | None:
    """The memory of each method of the paper's comparisons, one name each (``MEMORY_KINDS``).

    Every :class:`RecurrentMemory` kind has ``num_blocks`` blocks of the preset's width and an
    FFN in block ``a = num_blocks // 2`` (the paper's block 4 of 6), where ``"recat"`` has its
    causal attention block:

    * ``"recat"``: ``rule`` in every block but ``a``, causal attention in ``a`` (the paper);
    * ``"recurrent_only"``: ``rule`` in every block (no attention);
    * ``"attention_only"``: causal attention in every block (the preset's attention options;
      not parameter-matched: an attention block is smaller than a Mamba-2 block);
    * ``"none"``: ``None`` (the decoder sees only ``z``);
    * the baselines' kinds (:mod:`recat_rl.baselines`): ``"lstm"`` / ``"gru"`` stacks,
      ``"short_history"`` and ``"gated_retrieval"``.

    ``options`` are those of ``MEMORY_OPTIONS``; each kind takes the ones its
    :class:`MemoryKind` ``uses``; a swept one (``SWEPT_OPTIONS``) it does not use must keep
    its default.

    Examples:
        >>> build_memory("recurrent_only", "tiny", 64, num_blocks=2).mixer.layers
        ('mamba2', 'mamba2')
        >>> build_memory("none", "tiny", 64, d_state=32)
        Traceback (most recent call last):
        ...
        ValueError: d_state: 32 has no effect on memory='none'; expected the default None
    """
    if kind not in MEMORY_KINDS:
        raise ValueError(f"memory: unknown kind {kind!r}; expected one of {list(MEMORY_KINDS)}")
    unknown = sorted(set(options) - set(MEMORY_OPTIONS))
    if unknown:
        raise ValueError(f"options: unknown {unknown}; expected some of {list(MEMORY_OPTIONS)}")
    spec = MEMORY_KINDS[kind]
    chosen = {name: options.get(name, MEMORY_OPTIONS[name]) for name in spec.uses}
    for name, value in options.items():
        if name in SWEPT_OPTIONS and name not in spec.uses and value != MEMORY_OPTIONS[name]:
            raise ValueError(
                f"{name}: {value!r} has no effect on memory={kind!r}; expected the default "
                f"{MEMORY_OPTIONS[name]!r}"
            )
    return spec.build(preset, width, **chosen)
