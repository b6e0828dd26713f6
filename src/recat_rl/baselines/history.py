"""``ShortHistory``: the last ``window`` frame features at a ``stride``, as recurrent state.

The paper's short-history extension of its baselines (DP-H, X-VLA-H): at control step ``t`` of
an episode the policy sees the features of the frames

    t - (W - 1) s, ..., t - 2 s, t - s, t        (W = ``window`` = 8, s = ``stride`` = 10)

written oldest first to ``("recat", "history", "features") [*B, W, D]``, with
``("recat", "history", "valid") [*B, W]`` False for the slots before the episode start; those
slots hold zeros (for a decoder they are one constant "empty" token after its layer norm, so
nothing from before the window and nothing from another episode can reach the output).

State (TorchRL style: a :class:`~recat_rl.modules.recurrent.RecurrentModule`, which owns the
modes, ``is_init``, state reads, the ``("next", key)`` write-back and the primer): a ring buffer
``("recat", "history", "buffer") [*B, L, D]`` of the last ``L = (W - 1) s`` features (70 by
default; slot ``e mod L`` holds the feature of episode step ``e``) and the episode step
``("recat", "history", "count") [*B]`` (int64). This is the exact minimum: every one of the
last ``L`` features is read again within the next ``L`` steps.

* ``step`` (sequential mode, collectors): read the window, then write ``z_t`` to slot
  ``t mod L``;
* ``sequence`` (recurrent mode, losses): one gather over ``[stored past (L), z_0 .. z_{T-1}]``
  per row, no loop; every ``reset`` starts a new episode (:func:`episode_steps`).

Both copy the same values, so their outputs are identical (not only close).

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
from tensordict.utils import NestedKey

from recat_rl import keys
from recat_rl.modules.recurrent import RecurrentModule, Tensors


def episode_steps(reset: torch.Tensor | None, count0: torch.Tensor, T: int) -> torch.Tensor:
    """Episode step ``tau [N, T]`` of every entry of ``N`` rows of ``T`` steps.

    The row continues its stored episode at step ``count0 [N]`` (``reset[:, 0]`` is ignored: the
    stored state is zero at a true episode start), and every later ``reset [N, T]`` restarts the
    count at 0 (``None``: none does). ``tau - j < 0`` then means: step ``t - j`` is not in
    ``t``'s episode.

    Examples:
        >>> episode_steps(torch.tensor([[True, False, True, False]]), torch.tensor([5]), 4).tolist()
        [[5, 6, 0, 1]]
        >>> episode_steps(None, torch.tensor([5]), 3).tolist()
        [[5, 6, 7]]
    """
    N = count0.shape[0]
    pos = torch.arange(T, device=count0.device).expand(N, T)
    if reset is None:
        return count0.view(N, 1) + pos
    reset = reset.clone()
    reset[:, 0] = False
    last = torch.where(reset, pos, -1).cummax(dim=1).values
    return torch.where(last < 0, count0.view(N, 1) + pos, pos - last)


def gather_steps(seq: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``seq [N, S, D]`` at ``index [N, ...]`` (entries of the step axis) -> ``[N, ..., D]``."""
    N, D = seq.shape[0], seq.shape[-1]
    flat = index.reshape(N, -1, 1).expand(-1, -1, D)
    return seq.gather(1, flat).view(*index.shape, D)


class ShortHistory(RecurrentModule):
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
        span = max((window - 1) * stride, 1)  # L; one (unused) slot when window == 1
        super().__init__(
            {in_key: (width,)},
            [out_key, valid_key],
            {buffer_key: ((span, width), torch.float32), count_key: ((), torch.long)},
            is_init_key=is_init_key,
        )
        self.width, self.window, self.stride, self.span = width, window, stride, span
        self.in_key, self.out_key, self.valid_key = in_key, out_key, valid_key
        self.buffer_key, self.count_key = buffer_key, count_key
        lags = torch.arange(window - 1, -1, -1) * stride  # oldest first, 0 = the current step
        self.register_buffer("lags", lags, persistent=False)

    def step(self, inputs: Tensors, state: Tensors) -> tuple[Tensors, Tensors]:
        """Read the window of ``z_t`` from the ring buffer, then write ``z_t`` into it."""
        z, buffer, count = inputs[self.in_key], state[self.buffer_key], state[self.count_key]
        L, n = self.span, z.shape[0]
        src = count.view(n, 1) - self.lags  # episode step of each slot [N, W]
        valid = src >= 0
        past = gather_steps(buffer, src % L)
        feats = torch.where((self.lags == 0).view(1, -1, 1), z.unsqueeze(1).to(past.dtype), past)
        feats = feats.masked_fill(~valid.unsqueeze(-1), 0.0).to(z.dtype)
        new = buffer.clone()
        new[torch.arange(n, device=z.device), count % L] = z.to(new.dtype)
        outputs = {self.out_key: feats, self.valid_key: valid}
        return outputs, {self.buffer_key: new, self.count_key: count + 1}

    def sequence(
        self, inputs: Tensors, state0: Tensors, reset: torch.Tensor | None
    ) -> tuple[Tensors, Tensors]:
        """Every step's window by one gather over the stored past and ``z_0 .. z_{T-1}``."""
        z, buffer0, count0 = inputs[self.in_key], state0[self.buffer_key], state0[self.count_key]
        N, T, _ = z.shape
        L = self.span
        dev = z.device
        # ext[:, k] for k < L: the stored feature of episode step count0 - L + k; then z_0..z_T-1
        k = torch.arange(L, device=dev)
        past = gather_steps(buffer0, (count0.view(N, 1) - L + k) % L)
        ext = torch.cat([past.to(z.dtype), z], dim=1)
        tau = episode_steps(reset, count0, T)
        pos = torch.arange(T, device=dev).view(1, T, 1)
        valid = (tau.unsqueeze(-1) - self.lags) >= 0  # [N, T, W]
        index = (L + pos - self.lags).expand(N, T, -1)  # row step t - lag, in ext
        feats = gather_steps(ext, index).masked_fill(~valid.unsqueeze(-1), 0.0)
        # the buffer after the last step: slot r holds the latest episode step e = r (mod L)
        end = tau[:, -1:]
        e = end - (end - k) % L  # [N, L]
        last = gather_steps(ext, L + (T - 1) - (end - e)).masked_fill((e < 0).unsqueeze(-1), 0)
        outputs = {self.out_key: feats, self.valid_key: valid}
        return outputs, {self.buffer_key: last.to(buffer0.dtype), self.count_key: tau[:, -1] + 1}

    def extra_repr(self) -> str:
        return f"width={self.width}, window={self.window}, stride={self.stride}, buffer={self.span}"
