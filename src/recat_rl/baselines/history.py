"""``ShortHistory``: the last ``window`` frame features at a ``stride``, as recurrent state.

The paper's short-history extension of its baselines (DP-H, X-VLA-H): at control step ``t`` of
an episode the policy sees the features of the frames

    t - (W - 1) s, ..., t - 2 s, t - s, t        (W = ``window`` = 8, s = ``stride`` = 10)

written oldest first to ``("recat", "history", "features") [*B, W, D]``, with
``("recat", "history", "valid") [*B, W]`` False for the slots before the episode start; those
slots hold zeros (for a decoder they are one constant "empty" token after its layer norm, so
nothing from before the window and nothing from another episode can reach the output).

State (TorchRL style, like :class:`~recat_rl.modules.memory_cell.MemoryCell`): a ring buffer
``("recat", "history", "buffer") [*B, L, D]`` of the last ``L = (W - 1) s`` features (70 by
default; slot ``e mod L`` holds the feature of episode step ``e``) and the episode step
``("recat", "history", "count") [*B]`` (int64). This is the exact minimum: every one of the
last ``L`` features is read again within the next ``L`` steps. The module writes the updated
state to ``("next", <key>)`` and zeroes it where ``"is_init"`` is true.

Modes (TorchRL's :func:`~torchrl.modules.set_recurrent_mode`):

* sequential (collectors): ``[*B]`` input, read the window, then write ``z_t`` to slot
  ``t mod L``;
* recurrent (losses): ``[*B, T]`` input; one gather over ``[stored past (L), z_0 .. z_{T-1}]``
  per row, no loop. Each row starts from its stored state (zero at a true episode start, the
  carried state for a replay slice that starts mid-episode) and every later ``is_init`` starts
  a new episode. The ``"next"`` buffer is exact at the last step of each row and zero elsewhere
  (as in TorchRL's cells); the ``"next"`` count is exact at every step.

Both modes copy the same values, so their outputs are identical (not only close).

:class:`EpisodeState` is the shared base: state specs, primer, ``is_init`` reading, mode
dispatch, and :func:`episode_steps`, the episode step of every entry of a ``[B, T]`` row.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.modules import set_recurrent_mode
    >>> hist = ShortHistory(4, window=3, stride=2)
    >>> z = torch.arange(6.).view(1, 6, 1).expand(1, 6, 4)
    >>> td = TensorDict({("recat", "z"): z, "is_init": torch.tensor([[1, 0, 0, 0, 0, 0]]).bool()},
    ...                 [1, 6])
    >>> with set_recurrent_mode(True):
    ...     out = hist(td)
    >>> out["recat", "history", "features"][0, 5, :, 0].tolist()  # steps 1, 3, 5
    [1.0, 3.0, 5.0]
    >>> out["recat", "history", "valid"][0, 1].tolist()  # step 1: steps -3 and -1 do not exist
    [False, False, True]
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.modules import recurrent_mode

from recat_rl import keys
from recat_rl.modules.memory_cell import MemoryCell

StateSpecs = dict[tuple[str, ...], tuple[tuple[int, ...], torch.dtype]]


def episode_steps(is_init: torch.Tensor, count0: torch.Tensor) -> torch.Tensor:
    """Episode step ``tau [N, T]`` of every entry of ``N`` rows of ``T`` steps.

    The row continues its stored episode at step ``count0 [N]`` (also where ``is_init[:, 0]``
    is true: the stored state is zero at a true episode start), and every later ``is_init``
    restarts the count at 0. ``tau - j < 0`` then means: step ``t - j`` is not in ``t``'s
    episode.

    Examples:
        >>> episode_steps(torch.tensor([[True, False, True, False]]), torch.tensor([5])).tolist()
        [[5, 6, 0, 1]]
    """
    N, T = is_init.shape
    pos = torch.arange(T, device=is_init.device).expand(N, T)
    reset = is_init.clone()
    reset[:, 0] = False
    last = torch.where(reset, pos, -1).cummax(dim=1).values
    return torch.where(last < 0, count0.view(N, 1) + pos, pos - last)


def gather_steps(seq: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``seq [N, S, D]`` at ``index [N, ...]`` (entries of the step axis) -> ``[N, ..., D]``."""
    N, D = seq.shape[0], seq.shape[-1]
    flat = index.reshape(N, -1, 1).expand(-1, -1, D)
    return seq.gather(1, flat).view(*index.shape, D)


class EpisodeState(TensorDictModuleBase):
    """Base of the modules that keep per-episode buffers as TorchRL recurrent state.

    Subclasses set ``state_specs`` (per-row shape and dtype of each state key) and implement
    ``_step(td, x, state)`` on ``[N]`` rows (state already zeroed at ``is_init``) and
    ``_sequence(td, x, is_init, state0)`` on ``[N, T]`` rows; both return the output entries
    (shaped ``[N, ...]`` / ``[N, T, ...]``) including the ``("next", key)`` states.
    """

    _is_init = MemoryCell._is_init  # the same "is_init" checks and messages as every cell

    def __init__(
        self, in_key: NestedKey, is_init_key: NestedKey, state_specs: StateSpecs, width: int
    ) -> None:
        super().__init__()
        self.in_key, self.is_init_key, self.width = in_key, is_init_key, width
        self.state_specs = state_specs

    def state_keys(self, *, include_next: bool = False) -> list[tuple[str, ...]]:
        """The tensordict keys of the state (optionally also their ``"next"`` twins)."""
        ks = list(self.state_specs)
        return ks + [("next", *k) for k in ks] if include_next else ks

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """The primer that puts the zero state into an env's reset tensordicts."""
        return TensorDictPrimer(
            {k: Unbounded(shape=s, dtype=d) for k, (s, d) in self.state_specs.items()},
            expand_specs=True,
        )

    def _read_state(self, td: TensorDictBase, starts_episode: torch.Tensor) -> dict:
        n, out = td.shape[0], {}
        for key, (shape, dtype) in self.state_specs.items():
            value = td.get(key, None)
            if value is None:
                if not bool(starts_episode.all()):
                    raise KeyError(
                        f"{key!r}: state missing from the tensordict and not every row starts an "
                        "episode; add this module's make_tensordict_primer() to the env"
                    )
                value = torch.zeros(n, *shape, dtype=dtype, device=td.device)
            elif tuple(value.shape) != (n, *shape):
                raise ValueError(
                    f"{key!r}: expected state shape {[n, *shape]}, got {list(value.shape)} "
                    "(is the env's primer from another module?)"
                )
            out[key] = value
        return out

    def _input(self, td: TensorDictBase, ndim: int) -> torch.Tensor:
        x = td.get(self.in_key, None)
        if x is None or x.dim() != ndim or x.shape[-1] != self.width:
            got = None if x is None else list(x.shape)
            raise ValueError(f"{self.in_key!r}: expected shape [*B, {self.width}], got {got}")
        return x

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if recurrent_mode():
            if tensordict.ndim == 0:
                raise ValueError("tensordict: recurrent mode needs a time dim, got a 0-d one")
            shaped = (
                tensordict.unsqueeze(0)
                if tensordict.ndim == 1
                else tensordict.reshape(-1, tensordict.shape[-1])
            )
            is_init = self._is_init(shaped)
            state0 = self._read_state(shaped[:, 0], is_init[:, 0])
            out = self._sequence(shaped, self._input(shaped, 3), is_init, state0)
            lead = 2
        else:
            names = [n for n in (tensordict.names if tensordict.ndim else []) if n is not None]
            if "time" in names:
                raise ValueError(
                    f"tensordict: got shape {list(tensordict.shape)} with a 'time' dim outside "
                    "recurrent mode; wrap the call in torchrl.modules.set_recurrent_mode(True)"
                )
            flat = tensordict.reshape(-1)
            is_init = self._is_init(flat)
            state = self._read_state(flat, is_init)
            if bool(is_init.any()):
                state = {
                    k: torch.where(is_init.view(-1, *[1] * (v.dim() - 1)), 0, v)
                    for k, v in state.items()
                }
            out = self._step(flat, self._input(flat, 2), state)
            lead = 1
        for k, v in out.items():
            tensordict.set(k, v.reshape(tensordict.shape + v.shape[lead:]))
        return tensordict


class ShortHistory(EpisodeState):
    """The window of the last ``window`` features at ``stride``; see the module docstring.

    Args:
        width: ``D``, the feature width.
        window: ``W``, frames in the window (the current one included).
        stride: ``s``, control steps between two frames of the window.
        in_key / out_key / valid_key: ``z``, the window ``[*B, W, D]``, its validity ``[*B, W]``.
        buffer_key / count_key / is_init_key: the state keys and the episode-start flag.
    """

    def __init__(
        self,
        width: int,
        window: int = 8,
        stride: int = 10,
        *,
        in_key: NestedKey = keys.Z,
        out_key: NestedKey = keys.HISTORY_FEATURES,
        valid_key: NestedKey = keys.HISTORY_VALID,
        buffer_key: tuple[str, ...] = keys.HISTORY_BUFFER,
        count_key: tuple[str, ...] = keys.HISTORY_COUNT,
        is_init_key: NestedKey = keys.IS_INIT,
    ) -> None:
        for name, value in (("width", width), ("window", window), ("stride", stride)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
        self.window, self.stride = window, stride
        self.span = max((window - 1) * stride, 1)  # L; one (unused) slot when window == 1
        specs = {buffer_key: ((self.span, width), torch.float32), count_key: ((), torch.long)}
        super().__init__(in_key, is_init_key, specs, width)
        self.out_key, self.valid_key = out_key, valid_key
        self.buffer_key, self.count_key = buffer_key, count_key
        self.in_keys = [in_key, is_init_key, buffer_key, count_key]
        self.out_keys = [out_key, valid_key, ("next", *buffer_key), ("next", *count_key)]
        lags = torch.arange(window - 1, -1, -1) * stride  # oldest first, 0 = the current step
        self.register_buffer("lags", lags, persistent=False)

    def _step(self, td: TensorDictBase, z: torch.Tensor, state: dict) -> dict:
        buffer, count = state[self.buffer_key], state[self.count_key]
        L, n = self.span, z.shape[0]
        src = count.view(n, 1) - self.lags  # episode step of each slot [N, W]
        valid = src >= 0
        past = gather_steps(buffer, src % L)
        feats = torch.where((self.lags == 0).view(1, -1, 1), z.unsqueeze(1).to(past.dtype), past)
        feats = feats.masked_fill(~valid.unsqueeze(-1), 0.0).to(z.dtype)
        new = buffer.clone()
        new[torch.arange(n, device=z.device), count % L] = z.to(new.dtype)
        return {
            self.out_key: feats,
            self.valid_key: valid,
            ("next", *self.buffer_key): new,
            ("next", *self.count_key): count + 1,
        }

    def _sequence(
        self, td: TensorDictBase, z: torch.Tensor, is_init: torch.Tensor, state0: dict
    ) -> dict:
        buffer0, count0 = state0[self.buffer_key], state0[self.count_key]
        N, T, _ = z.shape
        L = self.span
        dev = z.device
        # ext[:, k] for k < L: the stored feature of episode step count0 - L + k; then z_0..z_T-1
        k = torch.arange(L, device=dev)
        past = gather_steps(buffer0, (count0.view(N, 1) - L + k) % L)
        ext = torch.cat([past.to(z.dtype), z], dim=1)
        tau = episode_steps(is_init, count0)
        pos = torch.arange(T, device=dev).view(1, T, 1)
        valid = (tau.unsqueeze(-1) - self.lags) >= 0  # [N, T, W]
        index = (L + pos - self.lags).expand(N, T, -1)  # row step t - lag, in ext
        feats = gather_steps(ext, index).masked_fill(~valid.unsqueeze(-1), 0.0)
        # the buffer after the last step: slot r holds the latest episode step e = r (mod L)
        end = tau[:, -1:]
        e = end - (end - k) % L  # [N, L]
        last = gather_steps(ext, L + (T - 1) - (end - e)).masked_fill((e < 0).unsqueeze(-1), 0)
        grid = torch.zeros(N, T, L, self.width, dtype=buffer0.dtype, device=dev)
        grid[:, -1] = last.to(buffer0.dtype)
        return {
            self.out_key: feats,
            self.valid_key: valid,
            ("next", *self.buffer_key): grid,
            ("next", *self.count_key): tau + 1,
        }

    def extra_repr(self) -> str:
        return f"width={self.width}, window={self.window}, stride={self.stride}, buffer={self.span}"
