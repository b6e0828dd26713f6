"""``RecurrentModule``: the one base of every recurrent TensorDict module, with TorchRL's contract.

A subclass declares its inputs, outputs and state (per-row shape and dtype of each state key)
and implements two methods on plain tensors:

* ``step(inputs, state) -> (outputs, new_state)`` on ``[N]`` rows: one control step;
* ``sequence(inputs, state0, reset) -> (outputs, final_state)`` on ``[N, T]`` rows: ``T``
  steps from ``state0``, restarting from the zero state wherever ``reset [N, T]`` is true
  (``reset`` is ``None`` when no row restarts; it is never true at ``t = 0``). The default
  runs ``step`` ``T`` times; override it with a parallel form.

The base does everything else, the same way for every module (TorchRL's semantics, those of
``GRUModule`` / ``LSTMModule``, checked side by side in ``tests/test_torchrl_dropin.py``):

* the state specs, :meth:`~RecurrentModule.state_keys` and
  :meth:`~RecurrentModule.make_tensordict_primer` (the zero state of every key, which
  :func:`torchrl.modules.utils.get_primers_from_module` collects);
* **a missing state key reads as zeros** (in both modes); ``strict=True`` makes it a
  ``KeyError`` on a row that does not start an episode;
* **sequential mode** (default; collectors, inference): every leading dim is batch (also a
  ``[B, T]`` tensordict with a ``"time"`` dim, which ``strict=True`` refuses); one ``step``
  per entry, from the stored state, zeroed where ``"is_init"`` is true;
* **recurrent mode** (:func:`torchrl.modules.set_recurrent_mode`; losses, value estimators):
  the last dim is time (``[T]``, ``[B, T]``, ``[*B, T]``; a flat ``[B*T]`` slice sample is one
  row). Each row is cut at every ``is_init``; each piece starts from the state stored at its
  first step (collectors store zeros at resets, a replay slice that starts mid-episode stores
  the carried state); pieces of one length run as one ``sequence`` call. ``("next", key)``
  holds the exact state at the end of every piece (the step before each ``is_init``, and the
  last step), zeros elsewhere. A row without inner ``is_init`` is one ``sequence`` call;
  with ``next_state=False`` (no grids: :func:`without_next_state`) rows whose inner starts
  store zeros are one ``sequence`` call with ``reset``;
* the write-back: outputs at their keys and the new state at ``("next", key)``, shaped as the
  input tensordict; no in-place operation on inputs or parameters (``torch.func`` / ``vmap``).

Bad input fails alike everywhere: a missing ``"is_init"`` or input is a ``KeyError``; a state
or input of the wrong shape (e.g. a primer from another module) a ``ValueError`` naming the key.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.modules import set_recurrent_mode
    >>> class RunningSum(RecurrentModule):  # y_t = x_1 + ... + x_t within the episode
    ...     def __init__(self):
    ...         super().__init__({"x": (2,)}, ["y"], {("s",): ((2,), torch.float32)})
    ...     def step(self, inputs, state):
    ...         s = state[("s",)] + inputs["x"]
    ...         return {"y": s}, {("s",): s}
    >>> mod = RunningSum()
    >>> seq = TensorDict({"x": torch.ones(1, 5, 2), "is_init": torch.zeros(1, 5, 1).bool()},
    ...                  [1, 5])
    >>> seq["is_init"][0, [0, 3]] = True  # two episodes: steps 0-2 and 3-4
    >>> with set_recurrent_mode(True):
    ...     out = mod(seq)
    >>> out["y"][0, :, 0].tolist()
    [1.0, 2.0, 3.0, 1.0, 2.0]
    >>> out["next", "s"][0, :, 0].tolist()  # exact at the end of every piece, zero elsewhere
    [0.0, 0.0, 3.0, 0.0, 2.0]
    >>> mod(seq[:, 0])["next", "s"].tolist()  # one sequential step; the state reads as zeros
    [[1.0, 1.0]]
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules import recurrent_mode

from recat_rl import keys

Tensors = dict[NestedKey, torch.Tensor]
StateSpecs = Mapping[NestedKey, tuple[Sequence[int], torch.dtype | None]]


def _key_tuple(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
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


def _zero_where(mask: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """``value [N, ...]`` with the rows where ``mask [N]`` is true set to zero (out of place)."""
    return torch.where(mask.view(-1, *[1] * (value.dim() - 1)), 0, value)


class RecurrentModule(TensorDictModuleBase):
    """Base of the recurrent TensorDict modules; see the module docstring for the contract.

    Args:
        inputs: each input key with its per-row trailing shape (checked: a missing key is a
            ``KeyError``, another shape a ``ValueError``), or ``None`` (required, any shape).
        outputs: the keys ``step`` and ``sequence`` return (the state goes to ``"next"``).
        state_specs: per-row shape and dtype (``None``: float32) of every state key.
        optional_inputs: keys passed on to ``step`` / ``sequence`` only where present.
        is_init_key: the episode-start flag written by :class:`~torchrl.envs.InitTracker`.
        strict: opt-in checks (also settable later as ``module.strict``): refuse a missing state
            on a row that does not start an episode, and a ``"time"`` dim outside recurrent mode.
        next_state: write the ``("next", key)`` grids in recurrent mode (default, TorchRL's
            contract; step_mdp-style consumers and unshifted GAE read them). ``False`` (also
            settable, or for a block with :func:`without_next_state`) skips them for losses
            that never read them: the grid is ``T`` states per row, which for a large state
            (an SSM's ``[H, P, N]``, a KV cache) costs more memory traffic than the scan.

    ``in_keys`` are the inputs, ``is_init_key`` and the state keys; ``out_keys`` the outputs and
    the ``("next", key)`` of every state key.

    Examples:
        >>> from recat_rl.baselines.history import ShortHistory  # a subclass
        >>> hist = ShortHistory(4, window=3, stride=2)
        >>> hist.in_keys[:2], hist.state_keys()
        ([('recat', 'z'), 'is_init'], [('recat', 'history', 'buffer'), ('recat', 'history', 'count')])
        >>> hist.make_tensordict_primer().primers.zero()["recat", "history", "buffer"].shape
        torch.Size([4, 4])
    """

    def __init__(
        self,
        inputs: Mapping[NestedKey, Sequence[int] | None],
        outputs: Sequence[NestedKey],
        state_specs: StateSpecs,
        *,
        optional_inputs: Sequence[NestedKey] = (),
        is_init_key: NestedKey = keys.IS_INIT,
        strict: bool = False,
        next_state: bool = True,
    ) -> None:
        super().__init__()
        if not inputs:
            raise ValueError("inputs: expected at least one input key, got none")
        self._input_shapes = {k: None if s is None else tuple(s) for k, s in inputs.items()}
        self._optional_inputs = list(optional_inputs)
        self._state_specs = {
            _key_tuple(k): (tuple(shape), dtype or torch.float32)
            for k, (shape, dtype) in state_specs.items()
        }
        self._next_keys = {k: ("next", *k) for k in self._state_specs}
        self.is_init_key, self.strict, self.next_state = is_init_key, strict, next_state
        self.in_keys = [*inputs, *optional_inputs, is_init_key, *self._state_specs]
        self.out_keys = [*outputs, *self._next_keys.values()]

    # -- to implement --------------------------------------------------------------------
    def step(self, inputs: Tensors, state: Tensors) -> tuple[Tensors, Tensors]:
        """One step of ``N`` rows: ``inputs`` ``[N, ...]`` by key, ``state`` ``[N, ...]`` by state
        key (zeros at episode starts). Returns the outputs and the new state, ``[N, ...]``."""
        raise NotImplementedError(f"{type(self).__name__}: implement step(inputs, state)")

    def sequence(
        self, inputs: Tensors, state0: Tensors, reset: torch.Tensor | None
    ) -> tuple[Tensors, Tensors]:
        """``T`` steps of ``N`` rows: ``inputs`` ``[N, T, ...]``, ``state0`` ``[N, ...]``; the state
        restarts from zeros where ``reset [N, T]`` is true (``None``: nowhere). Returns the
        outputs ``[N, T, ...]`` and the state after the last step ``[N, ...]``.

        This default calls :meth:`step` once per time step (exact; ``T`` calls); modules with a
        parallel form (a chunked scan, one gather) override it.
        """
        T = next(iter(inputs.values())).shape[1]
        state, outs = dict(state0), []
        for t in range(T):
            if reset is not None and t:
                state = {k: _zero_where(reset[:, t], v) for k, v in state.items()}
            out, state = self.step({k: v[:, t] for k, v in inputs.items()}, state)
            outs.append(out)
        return {k: torch.stack([o[k] for o in outs], 1) for k in outs[0]}, state

    # -- state ---------------------------------------------------------------------------
    def state_keys(self, *, include_next: bool = False) -> list[tuple[str, ...]]:
        """The tensordict keys of the recurrent state (optionally also their ``"next"`` twins)."""
        ks = list(self._state_specs)
        return ks + list(self._next_keys.values()) if include_next else ks

    @property
    def state_numel(self) -> int:
        """Entries of the recurrent state per row: what a rollout stores at every step, twice
        (root and ``("next", ...)``), and what TorchRL's GAE copies again (``docs/rl.md``).

        Examples:
            >>> from recat_rl.modules import make_memory_cell
            >>> [make_memory_cell(r, 128).state_numel for r in ("mamba2", "mamba3", "gated_deltanet")]
            [2529, 4737, 5249]
        """
        return sum(math.prod(shape) for shape, _ in self._state_specs.values())

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The primer that puts this module's zero state into an env's reset tensordicts."""
        specs = {k: Unbounded(shape=s, dtype=d) for k, (s, d) in self._state_specs.items()}
        return TensorDictPrimer(specs, expand_specs=True)

    # -- reading -------------------------------------------------------------------------
    def _inputs(self, td: TensorDictBase) -> Tensors:
        out = {}
        for key, shape in self._input_shapes.items():
            x = td.get(key, None)
            if x is None:
                want = "" if shape is None else f" of shape [{', '.join(['*B', *map(str, shape)])}]"
                raise KeyError(f"{key!r}: missing input{want}")
            if shape is not None and x.shape != (*td.shape, *shape):
                raise ValueError(
                    f"{key!r}: expected shape {[*td.shape, *shape]}, got {list(x.shape)}"
                )
            out[key] = x
        for key in self._optional_inputs:
            x = td.get(key, None)
            if x is not None:
                out[key] = x
        return out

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

    def _filled(self, entries: dict, n: int, device) -> Tensors:
        """``{state key: [n, ...] tensor}`` from ``entries``, zeros where an entry is ``None``."""
        out = {}
        for key, value in entries.items():
            if value is None:
                shape, dtype = self._state_specs[key]
                value = torch.zeros(n, *shape, dtype=dtype, device=device)
            out[key] = value
        return out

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
        inputs = self._inputs(flat)
        is_init = self._is_init(flat)
        stored = self._stored_states(flat, is_init)
        if bool(is_init.any()):  # zero the state of the rows that start an episode
            stored = {k: None if v is None else _zero_where(is_init, v) for k, v in stored.items()}
        outputs, new = self.step(inputs, self._filled(stored, flat.shape[0], flat.device))
        lead = td.shape
        for key, v in outputs.items():
            td.set(key, v if flat is td else v.reshape((*lead, *v.shape[1:])))
        for key, next_key in self._next_keys.items():
            v = new[key]
            td.set(next_key, v if flat is td else v.reshape((*lead, *v.shape[1:])))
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
        inputs = self._inputs(shaped)
        is_init = self._is_init(shaped)
        stored = self._stored_states(shaped, is_init[:, 0])
        inner = torch.cat([torch.zeros_like(is_init[:, :1]), is_init[:, 1:]], dim=1)
        if T > 1 and bool(inner.any()):
            if self.next_state or any(
                v is not None and bool(v[inner].any()) for v in stored.values()
            ):
                outputs, nxt = self._run_pieces(inputs, is_init, stored)
            else:  # no grid wanted and zeros stored at every inner start: one pass with resets
                state0 = self._filled(
                    {k: None if v is None else v[:, 0] for k, v in stored.items()}, N, device
                )
                outputs, nxt = self.sequence(inputs, state0, inner)[0], {}
        else:  # one piece per row, from the state stored at its first step
            state0 = self._filled(
                {k: None if v is None else v[:, 0] for k, v in stored.items()}, N, device
            )
            outputs, final = self.sequence(inputs, state0, None)
            last = torch.arange(T - 1, N * T, T, device=device)  # flat index of each row's end
            nxt = {}
            if self.next_state:
                for key in self._state_specs:
                    f = final[key]
                    nxt[key] = _place(N * T, last, f).view(N, T, *f.shape[1:])
        lead = td.shape
        for key, v in outputs.items():
            td.set(key, v.reshape((*lead, *v.shape[2:])))
        for key, v in nxt.items():
            td.set(self._next_keys[key], v.reshape((*lead, *v.shape[2:])))
        return td

    def _run_pieces(self, inputs: Tensors, is_init: torch.Tensor, stored: dict):
        """Rows ``[N, T]`` cut at every ``is_init``: each piece runs from the state stored at its
        first step; pieces of one length run as one ``sequence`` call, so each call's final
        state is every piece's exact end state. Returns the outputs ``[N, T, ...]`` and the
        ``("next", key)`` grids ``[N, T, ...]`` (end states at piece ends, zeros elsewhere),
        all out of place."""
        N, T = is_init.shape
        device = is_init.device
        starts = torch.cat([torch.ones_like(is_init[:, :1]), is_init[:, 1:]], dim=1).reshape(-1)
        first = starts.nonzero().squeeze(-1)  # [P] flat index of each piece's first step
        length = torch.diff(first, append=first.new_full((1,), N * T))
        flat_inputs = {k: v.reshape(N * T, *v.shape[2:]) for k, v in inputs.items()}
        flat_stored = {
            k: None if v is None else v.reshape(N * T, *v.shape[2:]) for k, v in stored.items()
        }
        steps, outs, ends, finals = [], [], [], {k: [] for k in self._state_specs}
        for n in length.unique().tolist():
            sel = first[length == n]  # the pieces of length n
            idx = sel.unsqueeze(1) + torch.arange(n, device=device)  # [P_n, n]
            state0 = self._filled(
                {k: None if v is None else v[sel] for k, v in flat_stored.items()}, len(sel), device
            )
            out, final = self.sequence({k: v[idx] for k, v in flat_inputs.items()}, state0, None)
            steps.append(idx.reshape(-1))
            outs.append(out)
            ends.append(sel + n - 1)
            for key in finals:
                finals[key].append(final[key])
        order = torch.argsort(torch.cat(steps))
        outputs = {
            key: torch.cat([o[key].flatten(0, 1) for o in outs])[order].reshape(
                N, T, *outs[0][key].shape[2:]
            )
            for key in outs[0]
        }
        end = torch.cat(ends)
        nxt = {}
        if self.next_state:
            for key, fs in finals.items():
                f = torch.cat(fs)
                nxt[key] = _place(N * T, end, f).view(N, T, *f.shape[1:])
        return outputs, nxt


def _recurrent_modules(module: torch.nn.Module) -> list[RecurrentModule]:
    """Every :class:`RecurrentModule` in ``module``'s tree, also under ``nn.Module``
    attributes kept outside ``_modules`` (TorchRL losses hold their networks so), once each."""
    found, seen, todo = [], set(), [module]
    while todo:
        m = todo.pop()
        if id(m) in seen:
            continue
        seen.add(id(m))
        if isinstance(m, RecurrentModule):
            found.append(m)
        todo.extend(m.children())
        todo.extend(v for v in vars(m).values() if isinstance(v, torch.nn.Module))
    return found


@contextlib.contextmanager
def without_next_state(module: torch.nn.Module) -> Iterator[None]:
    """Within the block, every :class:`RecurrentModule` in ``module`` skips its recurrent-mode
    ``("next", key)`` grids (``next_state=False``); each module's setting is restored after.

    For losses that read only the outputs (imitation): the grids hold ``T`` states per row
    (a KV cache of ``max_context`` steps per step for attention), which costs more than the
    scan. Outputs are unchanged.

    Examples:
        >>> from recat_rl.modules.memory_cell import MemoryCell
        >>> cell = MemoryCell("mamba2", 32, in_key="x", out_key="y", d_state=16, head_dim=16)
        >>> with without_next_state(cell):
        ...     cell.next_state
        False
        >>> cell.next_state
        True

    A TorchRL ``LossModule`` (``ClipPPOLoss``, ...) keeps its networks outside its submodules
    (as plain attributes, with their parameters functionalised): they are searched too, so
    ``without_next_state(loss_fn)`` reaches the cell of its actor and critic.
    """
    cells = _recurrent_modules(module)
    saved = [c.next_state for c in cells]
    for c in cells:
        c.next_state = False
    try:
        yield
    finally:
        for c, s in zip(cells, saved, strict=True):
            c.next_state = s
