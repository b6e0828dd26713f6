"""LSTM and GRU as mixers, so classic recurrent cells fit the same memory contract.

``y_t = W_out h_t`` where ``h_t`` is the hidden state of a one-layer ``torch.nn.LSTM`` /
``torch.nn.GRU`` of width ``hidden_size`` (``W_out`` is the identity when
``hidden_size == d_model``). ``forward`` runs cuDNN-style whole-sequence calls between the
reset times of the batch (rows that reset at a boundary start from zeros there), so resets are
exact. State: ``"h" [hidden_size]`` (and ``"c" [hidden_size]`` for the LSTM).

"lstm" (and likewise "gru") names four things, one per entry point; they never meet, since each
entry point has its own namespace:

==================================  ===========================================================
name given to                       builds
==================================  ===========================================================
``make_memory_cell("lstm", d)``     TorchRL's own :class:`~torchrl.modules.LSTMModule` (one
                                    layer, ``hidden_size`` default ``d``): the reference cell of
                                    the PPO example and ``benchmarks/memory_cells.py``; every
                                    other name gives a ``MemoryCell`` of that update rule
``build_mixer("lstm", d)``          :class:`LSTMMixer` (this module): ``torch.nn.LSTM`` under the
(update rule, ``recat_rl.nn``)      mixer contract, one block of a ``MemoryStack``; registered
                                    by ``import recat_rl.baselines``
memory kind ``"lstm"``              the paper's LSTM baseline memory: a ``MemoryStack`` of
(``PolicyConfig.memory``)           ``num_blocks`` :class:`LSTMMixer` blocks of the preset's
                                    width with its FFN (``recat_rl.modules.memory``)
method ``"lstm"`` (``METHODS``,     the policy whose memory kind is ``"lstm"``; the name the
``recat-rl bench``, results files)  results files and the study tables use
==================================  ===========================================================

Examples:
    >>> import torch
    >>> lstm = LSTMMixer(16, hidden_size=24)
    >>> x = torch.randn(2, 9, 16)
    >>> y, state = lstm(x)
    >>> y_last, _ = lstm.step(x[:, -1], lstm(x[:, :-1])[1])
    >>> torch.allclose(y_last, y[:, -1], atol=1e-5)
    True
"""

from __future__ import annotations

import itertools
from typing import Any, ClassVar

import torch
from tensordict import TensorDict
from torch import nn

from recat_rl.nn.mixers.base import Mixer, StateShapes


class _RNNMixer(Mixer):
    width_option = "hidden_size"
    example_options: ClassVar[dict[int, dict[str, Any]]] = {32: dict(hidden_size=24), 64: {}}
    rnn_class: type[nn.RNNBase]
    state_names: tuple[str, ...]

    def __init__(self, d_model: int, *, hidden_size: int | None = None) -> None:
        super().__init__(d_model)
        self.hidden_size = hidden_size or d_model
        self.rnn = self.rnn_class(d_model, self.hidden_size, batch_first=True)
        self.out_proj = (
            nn.Identity() if self.hidden_size == d_model else nn.Linear(self.hidden_size, d_model)
        )

    def state_shapes(self) -> StateShapes:
        return {name: ((self.hidden_size,), None) for name in self.state_names}

    def _pack(self, state: TensorDict, dtype):
        hs = tuple(state[n].to(dtype).unsqueeze(0).contiguous() for n in self.state_names)
        return hs if len(hs) > 1 else hs[0]

    def _unpack(self, hs, like: TensorDict) -> TensorDict:
        hs = hs if isinstance(hs, tuple) else (hs,)
        values = {
            n: h.squeeze(0).to(like[n].dtype) for n, h in zip(self.state_names, hs, strict=True)
        }
        return TensorDict(values, batch_size=like.batch_size)

    def _forward(self, x, state, reset):
        T = x.shape[1]
        bounds = [0, T]
        if reset is not None:
            bounds = sorted({0, T, *torch.nonzero(reset.any(0)).flatten().tolist()})
        ys = []
        for a, b in itertools.pairwise(bounds):
            if reset is not None:
                state = state.apply(lambda s, a=a: torch.where(reset[:, a, None], 0.0, s))
            y, hs = self.rnn(x[:, a:b], self._pack(state, x.dtype))
            state = self._unpack(hs, state)
            ys.append(y)
        return self.out_proj(torch.cat(ys, 1)), state

    def _step(self, x, state):
        y, hs = self.rnn(x.unsqueeze(1), self._pack(state, x.dtype))
        return self.out_proj(y.squeeze(1)), self._unpack(hs, state)


class LSTMMixer(_RNNMixer):
    """One-layer LSTM mixer; see the module docstring."""

    rule = "lstm"
    rnn_class = nn.LSTM
    state_names = ("h", "c")


class GRUMixer(_RNNMixer):
    """One-layer GRU mixer; see the module docstring."""

    rule = "gru"
    rnn_class = nn.GRU
    state_names = ("h",)
