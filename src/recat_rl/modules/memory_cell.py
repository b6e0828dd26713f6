"""``MemoryCell``: any memory mixer as a drop-in for TorchRL's ``GRUModule`` / ``LSTMModule``.

The cell reads its input, the ``"is_init"`` flag (from :class:`~torchrl.envs.InitTracker`) and
its recurrent state from the tensordict, and writes its output and the updated state to
``("next", <state key>)``; :meth:`MemoryCell.make_tensordict_primer` gives the env the state
specs. A program that runs with ``GRUModule`` runs unchanged with a ``MemoryCell`` and means the
same thing: everything but the mixer's step and scan is
:class:`~recat_rl.modules.recurrent.RecurrentModule`'s (TorchRL's semantics: a missing state
reads as zeros, sequential and recurrent mode, the exact state at every piece end under
``"next"``, ``strict`` and ``next_state``; checked side by side in
``tests/test_torchrl_dropin.py``). The cell's ``step`` is the mixer's step, its ``sequence``
the mixer's chunked scan.

A KV cache kept out of replay storage (see ``RecurrentMemory.exclude_cache_transform``) reads as
zeros, which is exact only at true episode starts: sample such data with
``SliceSampler(..., init_key=None)`` from whole episodes, and set ``strict=True`` to refuse a
slice that starts mid-episode without its cache.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.modules import set_recurrent_mode
    >>> cell = MemoryCell("mamba2", 32, in_key="x", out_key="y", state_key_prefix=("mem",),
    ...                   d_state=16, head_dim=16)
    >>> td = TensorDict({"x": torch.randn(4, 32), "is_init": torch.zeros(4, 1, dtype=torch.bool)}, [4])
    >>> out = cell(td)  # no state in td: zeros, as GRUModule
    >>> out["y"].shape, out["next", "mem", "ssm"].shape
    (torch.Size([4, 32]), torch.Size([4, 4, 16, 16]))
    >>> seq = TensorDict({"x": torch.randn(2, 6, 32),
    ...                   "is_init": torch.zeros(2, 6, 1, dtype=torch.bool)}, [2, 6])
    >>> seq["is_init"][:, 0] = True
    >>> seq["is_init"][0, 3] = True  # row 0 holds two pieces: steps 0-2 and 3-5
    >>> with set_recurrent_mode(True):
    ...     nxt = cell(seq)["next", "mem", "ssm"]
    >>> [bool(nxt[0, t].any()) for t in range(6)]  # exact state at the end of every piece
    [False, False, True, False, False, True]
    >>> cell(seq)["y"].shape  # outside recurrent mode every leading dim is batch
    torch.Size([2, 6, 32])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from recat_rl import keys
from recat_rl.modules.recurrent import RecurrentModule, Tensors
from recat_rl.nn import build_mixer, mixer_class
from recat_rl.nn.mixers.base import Mixer


def cell_defaults(rule: str, d_model: int) -> dict:
    """The layout options a cell of ``rule`` at width ``d_model`` takes unless given: the
    rule's :meth:`~recat_rl.nn.mixers.base.Mixer.example_options_at` (``{}`` for a rule that
    declares none).

    A cell's state is stored at every step of every collected batch and moved through GAE and
    the replay buffer, so a drop-in for ``GRUModule(d_model)`` needs a small one: at width 128
    the Mamba-2 mixer's own defaults (``d_state=128``, ``head_dim=64``, ``expand=2``, the
    published language-model layout) hold 32,768 floats per env, 256 times the GRU's 128
    (PPO frames/s of both layouts: ``benchmarks/ppo_memory_cells.py``).

    Examples:
        >>> cell_defaults("mamba2", 128)
        {'d_state': 16, 'head_dim': 32, 'expand': 1}
        >>> MemoryCell("mamba2", 128).mixer.state_shapes()["ssm"][0]  # 4 heads of 32 x 16
        (4, 32, 16)
    """
    cls = mixer_class(rule)
    return cls.example_options_at(d_model) if cls.example_options else {}


class MemoryCell(RecurrentModule):
    """A mixer (``rule`` name or built :class:`~recat_rl.nn.mixers.base.Mixer`) as a recurrent module
    with ``GRUModule``'s contract (see the module docstring).

    Args:
        rule: an update rule name for :func:`recat_rl.nn.build_mixer`, or a built mixer.
        d_model: the width (needed with a rule name).
        in_key / out_key: input and output keys (default ``("recat","z")`` / ``("recat","m")``).
        state_key_prefix: the state of mixer entry ``e`` lives at ``(*state_key_prefix, *e)``.
        start_token: add a learned vector (zeros at init) to the input at the first step of
            every episode, the begin-of-sequence token a language model's SSM reads: a mixer
            whose gates see only the current input cannot otherwise tell an episode's first
            step from any other (to keep the first observation and ignore the rest, POPGym's
            ``RepeatFirst``), where a GRU's gates see its state. "First step" is part of the
            state (entry ``started``, 0 until the first step, 1 after), so it means the same in
            both modes and in replayed slices that start mid-episode.
        is_init_key / strict / next_state: as in :class:`~recat_rl.modules.recurrent.
            RecurrentModule`. Without ``next_state``, rows whose inner ``is_init`` steps store
            zeros (collector batches) also run as one scan with resets instead of one scan per
            piece length.
        compile_step: run the mixer's step (sequential mode: collectors, inference) through
            ``torch.compile`` (inductor, one graph, automatic dynamic shapes; also settable).
            Off by default: the first calls compile (seconds per batch size and grad mode),
            and a step that cannot be one graph raises there. The compiled graph is the
            mixer class's: cells of one rule and layout share it. Recurrent mode (the chunked
            scan) is not compiled. Speed: ``benchmarks/memory_cells.py``'s ``compiled`` rows.
        **options: mixer options (``d_state``, ``num_heads``, ``param_budget`` ...); those not
            given take :func:`cell_defaults`, not the mixer's own (language-model) defaults. A
            ``param_budget`` counts the cell's parameters, the start token included.
    """

    def __init__(
        self,
        rule: str | Mixer,
        d_model: int | None = None,
        *,
        in_key: NestedKey = keys.Z,
        out_key: NestedKey = keys.M,
        state_key_prefix: Sequence[str] = (*keys.MEMORY, "cell"),
        is_init_key: NestedKey = keys.IS_INIT,
        start_token: bool = True,
        strict: bool = False,
        next_state: bool = True,
        compile_step: bool = False,
        **options,
    ) -> None:
        if isinstance(rule, Mixer):
            if options or (d_model is not None and d_model != rule.d_model):
                raise ValueError("rule: a built mixer takes no d_model or options")
            mixer = rule
        else:
            if d_model is None:
                raise ValueError(f"d_model: required to build the {rule!r} mixer")
            options = {**cell_defaults(rule, d_model), **options}
            if start_token and "param_budget" in options:  # the budget covers the token too
                options["param_budget"] -= d_model
            mixer = build_mixer(rule, d_model, **options)
        prefix, shapes = tuple(state_key_prefix), mixer.state_shapes()
        specs = {(*prefix, k): spec for k, spec in shapes.items()}
        self._started_key = (*prefix, "started") if start_token else None
        if start_token:
            if "started" in shapes:
                raise ValueError(f"{rule!r}: the mixer has a state entry 'started' already")
            specs[self._started_key] = ((1,), torch.float32)
        super().__init__(
            {in_key: (mixer.d_model,)},
            [out_key],
            specs,
            is_init_key=is_init_key,
            strict=strict,
            next_state=next_state,
        )
        self.mixer = mixer
        self.compile_step = compile_step
        self.start_token = torch.nn.Parameter(torch.zeros(mixer.d_model)) if start_token else None
        self._mixer_keys = dict(zip(list(self._state_specs)[: len(shapes)], shapes, strict=True))
        self.in_key, self.out_key = in_key, out_key

    @property
    def d_model(self) -> int:
        return self.mixer.d_model

    def _with_start(
        self, x: torch.Tensor, state: Tensors, reset: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, Tensors]:
        """The mixer's input ``x + start_token * fresh`` and the ``started`` entry after ``x``'s
        steps (``x`` and nothing for a cell without a start token). ``fresh`` is 1 at an
        episode's first step: step 0 where the ``started`` state is 0, a later step of a
        ``[N, T, D]`` input where ``reset`` is true."""
        if self._started_key is None:
            return x, {}
        started = state[self._started_key]  # [N, 1]
        fresh = 1 - started
        if x.dim() == 3:
            later = torch.zeros_like(x[:, 1:, :1]) if reset is None else reset[:, 1:, None]
            fresh = torch.cat([fresh.unsqueeze(1), later.to(x.dtype)], dim=1)
        return x + fresh * self.start_token, {self._started_key: torch.ones_like(started)}

    def _mixer_step(self):
        """The mixer's ``step_entries``, compiled on first use with ``compile_step``."""
        if not self.compile_step:
            return self.mixer.step_entries
        compiled = self.__dict__.get("_compiled_step")
        if compiled is None:
            compiled = torch.compile(self.mixer.step_entries, fullgraph=True)
            self.__dict__["_compiled_step"] = compiled
        return compiled

    def __getstate__(self) -> dict:
        state = dict(super().__getstate__())  # copies and pickles compile again when used
        state.pop("_compiled_step", None)
        return state

    def step(self, inputs: Tensors, state: Tensors) -> tuple[Tensors, Tensors]:
        """The mixer's step (:meth:`~recat_rl.nn.mixers.base.Mixer.step_entries`)."""
        x, started = self._with_start(inputs[self.in_key], state)
        y, new = self._mixer_step()(x, {m: state[k] for k, m in self._mixer_keys.items()})
        return {self.out_key: y}, {**{k: new[m] for k, m in self._mixer_keys.items()}, **started}

    def sequence(
        self, inputs: Tensors, state0: Tensors, reset: torch.Tensor | None
    ) -> tuple[Tensors, Tensors]:
        """The mixer's chunked scan from ``state0``, with ``reset``."""
        x, started = self._with_start(inputs[self.in_key], state0, reset)
        state = TensorDict(
            {m: state0[k] for k, m in self._mixer_keys.items()}, batch_size=[x.shape[0]]
        )
        y, final = self.mixer(x, state, reset)
        return {self.out_key: y}, {
            **{k: final[m] for k, m in self._mixer_keys.items()},
            **started,
        }


def make_memory_cell(
    kind: str,
    d_model: int,
    *,
    in_key: NestedKey = keys.Z,
    out_key: NestedKey = keys.M,
    state_key_prefix: Sequence[str] = (*keys.MEMORY, "cell"),
    **options,
) -> TensorDictModuleBase:
    """One argument swaps the memory of an agent: ``"lstm"`` / ``"gru"`` give TorchRL's own
    :class:`~torchrl.modules.LSTMModule` / :class:`~torchrl.modules.GRUModule` (hidden size
    ``options["hidden_size"]``, default ``d_model``), any other name a :class:`MemoryCell` of
    that update rule. All read ``in_key`` and ``"is_init"``, write ``out_key``, keep their state
    under ``state_key_prefix`` and have ``make_tensordict_primer()``.

    Examples:
        >>> make_memory_cell("gru", 8, in_key="x", out_key="y").out_keys[0]
        'y'
        >>> type(make_memory_cell("mamba3", 32, d_state=8, head_dim=16)).__name__
        'MemoryCell'
    """
    prefix = tuple(state_key_prefix)
    if kind in ("lstm", "gru"):
        from torchrl.modules import GRUModule, LSTMModule

        hidden = options.pop("hidden_size", d_model)
        if options:
            raise ValueError(f"options: {sorted(options)} are not options of TorchRL's {kind}")
        states = ["h", "c"] if kind == "lstm" else ["h"]
        cls = LSTMModule if kind == "lstm" else GRUModule
        return cls(
            input_size=d_model,
            hidden_size=hidden,
            in_keys=[in_key, *[(*prefix, s) for s in states]],
            out_keys=[out_key, *[("next", *prefix, s) for s in states]],
        )
    return MemoryCell(
        kind, d_model, in_key=in_key, out_key=out_key, state_key_prefix=prefix, **options
    )
