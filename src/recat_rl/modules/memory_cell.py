"""``MemoryCell``: any memory mixer as a drop-in for TorchRL's ``GRUModule`` / ``LSTMModule``.

The cell reads its input, the ``"is_init"`` flag (from :class:`~torchrl.envs.InitTracker`) and
its recurrent state from the tensordict, and writes its output and the updated state to
``("next", <state key>)``; :meth:`MemoryCell.make_tensordict_primer` gives the env the state
specs. A program that runs with ``GRUModule`` runs unchanged with a ``MemoryCell`` and means the
same thing (TorchRL's semantics, checked side by side in ``tests/test_torchrl_dropin.py``):

* **a missing state key reads as zeros** (in both modes);
* **sequential mode** (default; collectors, inference): every leading dim is batch (also a
  ``[B, T]`` tensordict with a ``"time"`` dim); one ``step`` per entry, from the stored state,
  zeroed where ``is_init`` is true;
* **recurrent mode** (:func:`torchrl.modules.set_recurrent_mode`; losses, value estimators):
  the last dim is time (``[T]``, ``[B, T]``, ``[*B, T]``; a flat ``[B*T]`` slice sample is one
  row). Each row is cut at every ``is_init``; each piece starts from the state stored at its
  first step (collectors store zeros at resets, a replay slice that starts mid-episode stores
  the carried state) and runs as one chunked scan. ``("next", key)`` holds the exact state at
  the end of every piece (the step before each ``is_init``, and the last step), zeros elsewhere;
* **functional calls** (``torch.func.functional_call``, ``vmap`` over stacked parameters as in
  TorchRL's ensembles): no in-place operation touches inputs or parameters.

What stays checked: a state of the wrong shape (e.g. a primer from another module) and an input
of the wrong width are ``ValueError`` s naming the key. ``strict=True`` adds two opt-in checks:
a missing state on a row that does not start an episode is a ``KeyError`` (instead of zeros),
and a ``"time"`` dim outside recurrent mode is a ``ValueError`` (instead of batch).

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

import contextlib
from collections.abc import Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules import recurrent_mode

from recat_rl import keys
from recat_rl.nn import build_mixer
from recat_rl.nn.mixers.base import Mixer


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return key if isinstance(key, tuple) else (key,)


def _place(rows: int, index: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """``[rows, *values.shape[1:]]`` zeros holding ``values`` at ``index`` (dim 0).

    Written in place into the fresh zeros (an out-of-place ``index_put`` would copy the whole
    grid once more), except under ``torch.func`` transforms (``vmap``), where the values are
    wrapped tensors that cannot be written into a plain one.
    """
    grid = values.new_zeros(rows, *values.shape[1:])
    if torch._C._functorch.is_functorch_wrapped_tensor(values):
        return grid.index_put((index,), values)
    grid[index] = values
    return grid


class MemoryCell(TensorDictModuleBase):
    """A mixer (``rule`` name or built :class:`~recat_rl.nn.mixers.base.Mixer`) as a recurrent module
    with ``GRUModule``'s contract (see the module docstring).

    Args:
        rule: an update rule name for :func:`recat_rl.nn.build_mixer`, or a built mixer.
        d_model: the width (needed with a rule name).
        in_key / out_key: input and output keys (default ``("recat","z")`` / ``("recat","m")``).
        state_key_prefix: the state of mixer entry ``e`` lives at ``(*state_key_prefix, *e)``.
        is_init_key: the episode-start flag written by :class:`~torchrl.envs.InitTracker`.
        strict: opt-in checks (also settable later as ``cell.strict``): refuse a missing state on
            a row that does not start an episode, and a ``"time"`` dim outside recurrent mode.
        next_state: write the ``("next", key)`` grids in recurrent mode (default, TorchRL's
            contract; step_mdp-style consumers and unshifted GAE read them). ``False`` (also
            settable as ``cell.next_state``) skips them for losses that never read them: the
            grid is ``T`` states per row, which for a large state (an SSM's ``[H, P, N]``, a KV
            cache) costs more memory traffic than the scan itself. Without it, rows whose inner
            ``is_init`` steps store zeros (collector batches) also run as one scan with resets
            instead of one scan per piece length.
        **options: mixer options (``d_state``, ``num_heads``, ``param_budget`` ...).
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
        strict: bool = False,
        next_state: bool = True,
        **options,
    ) -> None:
        super().__init__()
        if isinstance(rule, Mixer):
            if options or (d_model is not None and d_model != rule.d_model):
                raise ValueError("rule: a built mixer takes no d_model or options")
            self.mixer = rule
        else:
            if d_model is None:
                raise ValueError(f"d_model: required to build the {rule!r} mixer")
            self.mixer = build_mixer(rule, d_model, **options)
        prefix = tuple(state_key_prefix)
        self._state_specs = {
            (*prefix, *_as_tuple(k)): spec for k, spec in self.mixer.state_shapes().items()
        }
        self._mixer_keys = {(*prefix, *_as_tuple(k)): k for k in self.mixer.state_shapes()}
        self._next_keys = {k: ("next", *k) for k in self._state_specs}
        self.in_key, self.out_key, self.is_init_key = in_key, out_key, is_init_key
        self.strict, self.next_state = strict, next_state
        self.in_keys = [in_key, is_init_key, *self._state_specs]
        self.out_keys = [out_key, *self._next_keys.values()]

    @property
    def d_model(self) -> int:
        return self.mixer.d_model

    def state_keys(self, *, include_next: bool = False) -> list[tuple[str, ...]]:
        """The tensordict keys of the recurrent state (optionally also their ``"next"`` twins)."""
        ks = list(self._state_specs)
        return ks + [("next", *k) for k in ks] if include_next else ks

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The primer that puts this cell's zero state into an env's reset tensordicts."""
        specs = {
            k: Unbounded(shape=shape, dtype=dtype or torch.float32)
            for k, (shape, dtype) in self._state_specs.items()
        }
        return TensorDictPrimer(specs, expand_specs=True)

    # -- reading -------------------------------------------------------------------------
    def _is_init(self, td: TensorDictBase) -> torch.Tensor:
        is_init = td.get(self.is_init_key, None)
        if is_init is None:
            raise KeyError(
                f"{self.is_init_key!r}: missing; add torchrl.envs.InitTracker() to the env "
                f"(expected a bool tensor of shape {list(td.shape)} or {[*td.shape, 1]})"
            )
        if is_init.shape == (*td.shape, 1):
            is_init = is_init.squeeze(-1)
        if is_init.shape != td.shape:
            raise ValueError(
                f"{self.is_init_key!r}: expected shape {[*td.shape, 1]}, got {list(is_init.shape)}"
            )
        return is_init if is_init.dtype == torch.bool else is_init.bool()

    def _input(self, td: TensorDictBase) -> torch.Tensor:
        x = td.get(self.in_key, None)
        if x is None:
            raise KeyError(f"{self.in_key!r}: missing input of shape [*B, {self.d_model}]")
        if x.shape != (*td.shape, self.d_model):
            raise ValueError(
                f"{self.in_key!r}: expected shape {[*td.shape, self.d_model]}, got {list(x.shape)}"
            )
        return x

    def _stored_states(
        self, td: TensorDictBase, starts_episode: torch.Tensor
    ) -> dict[tuple[str, ...], torch.Tensor | None]:
        """The stored state entries of ``td`` (``None`` where absent), shape-checked.

        ``starts_episode`` (the ``is_init`` of the rows' first steps) only serves the opt-in
        ``strict`` check. Present entries are returned as they are (no copy).
        """
        lead, values = tuple(td.shape), {}
        for key, (shape, _) in self._state_specs.items():
            value = td.get(key, None)
            if value is None:
                if self.strict and not bool(starts_episode.all()):
                    raise KeyError(
                        f"{key!r}: recurrent state missing from the tensordict and not every "
                        "row starts an episode (strict=True); add this module's "
                        "make_tensordict_primer() to the env, or keep the key in storage"
                    )
            elif value.shape != (*lead, *shape):
                raise ValueError(
                    f"{key!r}: expected state shape {[*lead, *shape]}, got {list(value.shape)} "
                    "(is the env's primer from another module?)"
                )
            values[key] = value
        return values

    def _zeros(self, key: tuple[str, ...], n: int, device) -> torch.Tensor:
        shape, dtype = self._state_specs[key]
        return torch.zeros(n, *shape, dtype=dtype or torch.float32, device=device)

    def _mixer_state(self, entries: dict, n: int, device) -> TensorDict:
        """The mixer's state TensorDict from ``{state key: [n, ...] tensor or None}``."""
        values = {
            self._mixer_keys[k]: self._zeros(k, n, device) if v is None else v
            for k, v in entries.items()
        }
        return TensorDict(values, batch_size=[n], device=device)

    # -- forward -------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if recurrent_mode():
            return self._forward_recurrent(tensordict)
        if self.strict:
            names = [n for n in (tensordict.names if tensordict.ndim else []) if n is not None]
            if "time" in names:
                raise ValueError(
                    f"tensordict: got shape {list(tensordict.shape)} with a 'time' dim outside "
                    "recurrent mode (strict=True); wrap the call in "
                    "torchrl.modules.set_recurrent_mode(True)"
                )
        return self._forward_sequential(tensordict)

    def _forward_sequential(self, td: TensorDictBase) -> TensorDictBase:
        flat = td if td.ndim == 1 else td.reshape(-1)
        n, device = flat.shape[0], flat.device
        x = self._input(flat)
        is_init = self._is_init(flat)
        stored = self._stored_states(flat, is_init)
        if bool(is_init.any()):  # zero the state of the rows that start an episode
            stored = {
                k: None if v is None else torch.where(is_init.view(-1, *[1] * (v.dim() - 1)), 0, v)
                for k, v in stored.items()
            }
        state = {
            self._mixer_keys[k]: self._zeros(k, n, device) if v is None else v
            for k, v in stored.items()
        }
        y, new = self.mixer.step_entries(x, state)
        lead = td.shape
        if flat is not td:
            y = y.reshape((*lead, *y.shape[1:]))
        td.set(self.out_key, y)
        for key, mkey in self._mixer_keys.items():
            v = new[mkey]
            td.set(self._next_keys[key], v if flat is td else v.reshape((*lead, *v.shape[1:])))
        return td

    def _forward_recurrent(self, td: TensorDictBase) -> TensorDictBase:
        if td.ndim == 0:
            raise ValueError("tensordict: recurrent mode needs a time dim, got a 0-d tensordict")
        shaped = (
            td.unsqueeze(0)
            if td.ndim == 1
            else td
            if td.ndim == 2
            else td.reshape(-1, td.shape[-1])
        )
        N, T = shaped.shape
        device = shaped.device
        x = self._input(shaped)
        is_init = self._is_init(shaped)
        stored = self._stored_states(shaped, is_init[:, 0])
        inner = torch.cat([torch.zeros_like(is_init[:, :1]), is_init[:, 1:]], dim=1)
        if T > 1 and bool(inner.any()):
            if self.next_state or any(
                v is not None and bool(v[inner].any()) for v in stored.values()
            ):
                y, nxt = self._run_pieces(x, is_init, stored)
            else:  # no grid wanted and zeros stored at every inner start: one scan with resets
                state0 = self._mixer_state(
                    {k: None if v is None else v[:, 0] for k, v in stored.items()}, N, device
                )
                y, nxt = self.mixer(x, state0, inner)[0], {}
        else:  # one piece per row, from the state stored at its first step
            state0 = self._mixer_state(
                {k: None if v is None else v[:, 0] for k, v in stored.items()}, N, device
            )
            y, final = self.mixer(x, state0)
            last = torch.arange(T - 1, N * T, T, device=device)  # flat index of each row's end
            nxt = {}
            if self.next_state:
                for key, mkey in self._mixer_keys.items():
                    f = final[mkey]
                    nxt[key] = _place(N * T, last, f).view(N, T, *f.shape[1:])
        lead = td.shape
        td.set(self.out_key, y.reshape((*lead, *y.shape[2:])))
        for key, v in nxt.items():
            td.set(self._next_keys[key], v.reshape((*lead, *v.shape[2:])))
        return td

    def _run_pieces(self, x: torch.Tensor, is_init: torch.Tensor, stored: dict):
        """Rows ``x [N, T, D]`` cut at every ``is_init``: each piece runs from the state stored
        at its first step; pieces of one length run as one batch, so each batch's final state
        is every piece's exact end state. Returns ``y [N, T, D]`` and the ``("next", key)``
        grids ``[N, T, ...]`` (end states at piece ends, zeros elsewhere), all out of place."""
        N, T, D = x.shape
        device = x.device
        starts = torch.cat([torch.ones_like(is_init[:, :1]), is_init[:, 1:]], dim=1).reshape(-1)
        first = starts.nonzero().squeeze(-1)  # [P] flat index of each piece's first step
        length = torch.diff(first, append=first.new_full((1,), N * T))
        x_flat = x.reshape(N * T, D)
        flat_stored = {
            k: None if v is None else v.reshape(N * T, *v.shape[2:]) for k, v in stored.items()
        }
        steps, ys, ends, finals = [], [], [], {k: [] for k in self._mixer_keys}
        for n in length.unique().tolist():
            sel = first[length == n]  # the pieces of length n
            idx = sel.unsqueeze(1) + torch.arange(n, device=device)  # [P_n, n]
            state0 = self._mixer_state(
                {k: None if v is None else v[sel] for k, v in flat_stored.items()}, len(sel), device
            )
            y, final = self.mixer(x_flat[idx], state0)
            steps.append(idx.reshape(-1))
            ys.append(y.reshape(-1, D))
            ends.append(sel + n - 1)
            for key, mkey in self._mixer_keys.items():
                finals[key].append(final[mkey])
        order = torch.argsort(torch.cat(steps))
        y = torch.cat(ys)[order].reshape(N, T, D)
        end = torch.cat(ends)
        nxt = {}
        if self.next_state:
            for key, fs in finals.items():
                f = torch.cat(fs)
                nxt[key] = _place(N * T, end, f).view(N, T, *f.shape[1:])
        return y, nxt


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


@contextlib.contextmanager
def without_next_state(module: torch.nn.Module) -> Iterator[None]:
    """Within the block, every :class:`MemoryCell` in ``module`` skips its recurrent-mode
    ``("next", key)`` grids (``next_state=False``); each cell's setting is restored after.

    For losses that read only the outputs (imitation): the grids hold ``T`` states per row
    (a KV cache of ``max_context`` steps per step for attention), which costs more than the
    scan. Outputs are unchanged.

    Examples:
        >>> cell = MemoryCell("mamba2", 32, in_key="x", out_key="y", d_state=16, head_dim=16)
        >>> with without_next_state(cell):
        ...     cell.next_state
        False
        >>> cell.next_state
        True
    """
    cells = [m for m in module.modules() if isinstance(m, MemoryCell)]
    saved = [c.next_state for c in cells]
    for c in cells:
        c.next_state = False
    try:
        yield
    finally:
        for c, s in zip(cells, saved, strict=True):
            c.next_state = s
