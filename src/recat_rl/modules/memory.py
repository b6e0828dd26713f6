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

from collections.abc import Mapping, Sequence

from tensordict.utils import NestedKey
from torchrl.envs import ExcludeTransform

from recat_rl import keys
from recat_rl.modules.history import ShortHistory
from recat_rl.modules.memory_cell import MemoryCell
from recat_rl.modules.retrieval import GatedRetrievalMemory
from recat_rl.nn import count_parameters, match_width
from recat_rl.nn.memory_stack import MemoryStack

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


MEMORY_KINDS = (
    "recat",
    "none",
    "lstm",
    "gru",
    "attention_only",
    "recurrent_only",
    "short_history",
    "gated_retrieval",
)


def build_memory(
    kind: str,
    preset: str,
    width: int,
    *,
    rule: str = "mamba2",
    num_blocks: int = 6,
    d_state: int | None = None,
    history_window: int = 8,
    history_stride: int = 10,
    retrieval_capacity: int = 32,
    retrieval_every: int = 10,
) -> RecurrentMemory | ShortHistory | GatedRetrievalMemory | None:
    """The memory of each baseline of the paper's comparisons, one name each (``MEMORY_KINDS``).

    Every :class:`RecurrentMemory` kind has ``num_blocks`` blocks of the preset's width and an
    FFN in block ``a = num_blocks // 2`` (the paper's block 4 of 6), where ``"recat"`` has its
    causal attention block:

    * ``"recat"``: ``rule`` in every block but ``a``, causal attention in ``a`` (the paper);
    * ``"recurrent_only"``: ``rule`` in every block (no attention);
    * ``"attention_only"``: causal attention in every block (the preset's attention options;
      not parameter-matched: an attention block is smaller than a Mamba-2 block);
    * ``"lstm"`` / ``"gru"``: a one-layer LSTM / GRU in every block, each at the parameter count
      of the Mamba-2 block it replaces. These are :class:`~recat_rl.nn.rnn.LSTMMixer` /
      ``GRUMixer``, which wrap ``torch.nn.LSTM`` / ``torch.nn.GRU`` (the same cuDNN module that
      TorchRL's :class:`~torchrl.modules.LSTMModule` wraps), not ``LSTMModule`` itself: the
      stack needs the mixer contract. ``make_memory_cell("lstm", ...)`` gives TorchRL's own
      module as a single cell;
    * ``"short_history"``: :class:`ShortHistory` (``history_window`` frames at
      ``history_stride``; no parameters), the decoder attends to the window;
    * ``"gated_retrieval"``: :class:`GatedRetrievalMemory` (``retrieval_capacity`` slots,
      written every ``retrieval_every`` steps);
    * ``"none"``: ``None`` (the decoder sees only ``z``).

    ``rule``, ``num_blocks`` and ``d_state`` apply to the stack kinds only; elsewhere the
    defaults are required, so that a sweep value is never silently ignored.

    Examples:
        >>> build_memory("recurrent_only", "tiny", 64, num_blocks=2).mixer.layers
        ('mamba2', 'mamba2')
        >>> build_memory("short_history", "tiny", 64).out_keys[0]
        ('recat', 'history', 'features')
    """
    if kind not in MEMORY_KINDS:
        raise ValueError(f"memory: unknown kind {kind!r}; expected one of {list(MEMORY_KINDS)}")
    stack = kind in ("recat", "recurrent_only", "attention_only", "lstm", "gru")
    fixed = {"rule": (rule, "mamba2")} if kind not in ("recat", "recurrent_only") else {}
    if not stack:
        fixed |= {"num_blocks": (num_blocks, 6), "d_state": (d_state, None)}
    for name, (value, default) in fixed.items():
        if value != default:
            raise ValueError(
                f"{name}: {value!r} has no effect on memory={kind!r}; expected the default "
                f"{default!r} (it applies to memory='recat' / 'recurrent_only')"
            )
    if kind == "none":
        return None
    if kind == "short_history":
        return ShortHistory(width, history_window, history_stride)
    if kind == "gated_retrieval":
        heads = PRESETS[preset]["attention"]["num_heads"] if preset in PRESETS else 4
        return GatedRetrievalMemory(width, retrieval_capacity, retrieval_every, num_heads=heads)
    middle = num_blocks // 2
    layout = {
        "recat": dict(rule=rule, attention_block=middle),
        "recurrent_only": dict(rule=rule, attention_block=None),
        "attention_only": dict(rule="attention", attention_block=None),
        "lstm": dict(rule="lstm", attention_block=None),
        "gru": dict(rule="gru", attention_block=None),
    }[kind]
    return RecurrentMemory.from_preset(
        preset, num_blocks=num_blocks, d_state=d_state, ffn_blocks=(middle,), **layout
    )
