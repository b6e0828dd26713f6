"""``MemoryCell``: any memory mixer as a TorchRL recurrent TensorDict module.

The pattern is TorchRL's :class:`~torchrl.modules.LSTMModule`: the cell reads its input, the
``"is_init"`` flag (from :class:`~torchrl.envs.InitTracker`) and its recurrent state from the
tensordict, and writes its output and the updated state to ``("next", <state key>)``.
:meth:`MemoryCell.make_tensordict_primer` gives the env the state specs.

Two modes, chosen by TorchRL's global :func:`torchrl.modules.set_recurrent_mode`:

* **sequential** (default; collectors, inference): input ``[*B]``, one ``step`` per row; the
  state is zeroed where ``is_init`` is true.
* **recurrent** (losses, training): input ``[*B, T]``; one chunked scan per row, starting from
  the state stored at the row's first step (zero at a true episode start, the carried state for
  a replay slice that starts mid-episode; TorchRL's ``SliceSampler`` marks every slice start
  with ``is_init``, and the stored state is used there), with every later ``is_init`` as a
  reset. The state
  written to ``("next", key)`` is exact at the last step of each row and zero elsewhere (as in
  TorchRL's cells): an intermediate SSM state is never materialised. Within a row a segment
  that ends before a reset needs no state, since the reset zeroes it.

A state key that is absent from the tensordict (for instance a KV cache kept out of replay
storage, see :meth:`MemoryCell.state_keys`) is read as zeros if every row starts an episode at
its first step (``is_init``), and is an error otherwise. Sample such data with
``SliceSampler(..., init_key=None)``, so that ``is_init`` marks only true episode starts.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.modules import set_recurrent_mode
    >>> cell = MemoryCell("mamba2", 32, in_key="x", out_key="y", state_key_prefix=("mem",),
    ...                   d_state=16, head_dim=16)
    >>> td = TensorDict({"x": torch.randn(4, 32), "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
    >>> out = cell(td)
    >>> out["y"].shape, out["next", "mem", "ssm"].shape
    (torch.Size([4, 32]), torch.Size([4, 4, 16, 16]))
    >>> seq = TensorDict({"x": torch.randn(4, 10, 32),
    ...                   "is_init": torch.zeros(4, 10, 1, dtype=torch.bool)}, [4, 10])
    >>> seq["is_init"][:, 0] = True
    >>> with set_recurrent_mode(True):
    ...     cell(seq)["y"].shape
    torch.Size([4, 10, 32])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules import recurrent_mode

from recat_rl import keys
from recat_rl.nn import build_mixer
from recat_rl.nn.mixer import Mixer


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return key if isinstance(key, tuple) else (key,)


class MemoryCell(TensorDictModuleBase):
    """A mixer (``rule`` name or built :class:`~recat_rl.nn.mixer.Mixer`) as a recurrent module.

    Args:
        rule: an update rule name for :func:`recat_rl.nn.build_mixer`, or a built mixer.
        d_model: the width (needed with a rule name).
        in_key / out_key: input and output keys (default ``("recat","z")`` / ``("recat","m")``).
        state_key_prefix: the state of mixer entry ``e`` lives at ``(*state_key_prefix, *e)``.
        is_init_key: the episode-start flag written by :class:`~torchrl.envs.InitTracker`.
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
        self.in_key, self.out_key, self.is_init_key = in_key, out_key, is_init_key
        self.in_keys = [in_key, is_init_key, *self._state_specs]
        self.out_keys = [out_key, *[("next", *k) for k in self._state_specs]]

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
        return is_init.bool()

    def _read_state(self, td: TensorDictBase, starts_episode: torch.Tensor) -> TensorDict:
        """The state at the rows of ``td`` (``[N]``), zeros for absent keys at episode starts.

        Present entries are used as they are (no copy): the per-step path allocates nothing here.
        """
        n = td.shape[0]
        values, missing = {}, []
        for key, (shape, _) in self._state_specs.items():
            value = td.get(key, None)
            if value is None:
                missing.append(key)
            elif tuple(value.shape) != (n, *shape):
                raise ValueError(
                    f"{key!r}: expected state shape {[n, *shape]}, got {list(value.shape)} "
                    "(is the env's primer from another module?)"
                )
            else:
                values[self._mixer_keys[key]] = value
        if missing:
            if not bool(starts_episode.all()):
                raise KeyError(
                    f"{missing[0]!r}: recurrent state missing from the tensordict and not every "
                    "row starts an episode; add this module's make_tensordict_primer() to the "
                    "env, or keep the key in storage"
                )
            zeros = self.mixer.init_state(n, device=td.device)
            values.update({self._mixer_keys[k]: zeros[self._mixer_keys[k]] for k in missing})
        return TensorDict(values, batch_size=[n], device=td.device)

    # -- forward -------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = tensordict.get(self.in_key, None)
        if x is None:
            raise KeyError(f"{self.in_key!r}: missing input of shape [*B, {self.d_model}]")
        if recurrent_mode():
            return self._forward_recurrent(tensordict)
        names = tensordict.names if tensordict.ndim else []
        if "time" in [n for n in names if n is not None]:
            raise ValueError(
                f"tensordict: got shape {list(tensordict.shape)} with a 'time' dim outside "
                "recurrent mode; wrap the call in torchrl.modules.set_recurrent_mode(True)"
            )
        return self._forward_sequential(tensordict)

    def _forward_sequential(self, td: TensorDictBase) -> TensorDictBase:
        flat = td.reshape(-1)
        x = flat.get(self.in_key)
        if x.shape[-1] != self.d_model or x.dim() != 2:
            raise ValueError(
                f"{self.in_key!r}: expected shape {[*td.shape, self.d_model]}, got {list(td.get(self.in_key).shape)}"
            )
        is_init = self._is_init(flat)
        state = self._read_state(flat, is_init)
        if bool(is_init.any()):
            state = state.apply(lambda s: torch.where(is_init.view(-1, *[1] * (s.dim() - 1)), 0, s))
        y, new = self.mixer.step(x, state)
        out = {self.out_key: y}
        for key, mkey in self._mixer_keys.items():
            out[("next", *key)] = new[mkey]
        for k, v in out.items():
            td.set(k, v.reshape(td.shape + v.shape[1:]))
        return td

    def _forward_recurrent(self, td: TensorDictBase) -> TensorDictBase:
        if td.ndim == 0:
            raise ValueError("tensordict: recurrent mode needs a time dim, got a 0-d tensordict")
        shaped = td.unsqueeze(0) if td.ndim == 1 else td.reshape(-1, td.shape[-1])
        N, T = shaped.shape
        x = shaped.get(self.in_key)
        if x.shape[-1] != self.d_model or x.dim() != 3:
            raise ValueError(
                f"{self.in_key!r}: expected shape {[*td.shape, self.d_model]}, got {list(td.get(self.in_key).shape)}"
            )
        is_init = self._is_init(shaped)
        first = shaped[:, 0]
        state0 = self._read_state(first, is_init[:, 0])
        reset = is_init.clone()
        reset[:, 0] = False  # the first step starts from its stored state (zero at true starts)
        y, final = self.mixer(x, state0, reset)
        out = {self.out_key: y}
        for key, mkey in self._mixer_keys.items():
            f = final[mkey]
            grid = torch.zeros(N, T, *f.shape[1:], dtype=f.dtype, device=f.device)
            grid[:, -1] = f
            out[("next", *key)] = grid
        for k, v in out.items():
            td.set(k, v.reshape(td.shape + v.shape[2:]))
        return td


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
