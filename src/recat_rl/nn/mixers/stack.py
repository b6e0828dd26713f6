"""ReCAT's memory stack: pre-norm residual blocks of mixers, optional FFNs, a final norm.

For block ``i`` with mixer ``f_i`` (any rule of :func:`recat_rl.nn.build_mixer`)::

    x <- x + f_i(RMSNorm(x))            (with the block's own recurrent state)
    x <- x + FFN_i(RMSNorm(x))          (only in blocks with an FFN)
    m  = RMSNorm(x)                     (the readout: normalised output of the last block)

The stack itself follows the :class:`~recat_rl.nn.mixers.base.Mixer` contract; its state nests each
block's state under ``"block<i>"``. The paper's default is :meth:`MemoryStack.paper`-like
``layers=("mamba2",)*3 + ("attention",) + ("mamba2",)*2`` with an FFN only in the attention
block, width 768 and ``d_state=128``.

Examples:
    >>> import torch
    >>> stack = MemoryStack(32, layers=("mamba2", "attention"), ffn=(False, True),
    ...                     options={"mamba2": dict(d_state=16, head_dim=16),
    ...                              "attention": dict(num_heads=2, max_context=64)})
    >>> y, state = stack(torch.randn(2, 7, 32))
    >>> y.shape, sorted(state.keys())
    (torch.Size([2, 7, 32]), ['block0', 'block1'])
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict
from torch import nn

from recat_rl.nn import build_mixer
from recat_rl.nn.mixers.base import Mixer, StateShapes


class FeedForward(nn.Module):
    """``Linear -> GELU -> Linear`` with hidden width ``mult * d_model``."""

    def __init__(self, d_model: int, mult: int = 4) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(d_model, mult * d_model), nn.GELU(), nn.Linear(mult * d_model, d_model)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class MemoryStack(Mixer):
    """A stack of pre-norm residual mixer blocks; see the module docstring.

    Args:
        d_model: width of every block.
        layers: the update rule of each block, e.g. ``("mamba2", "attention")``.
        ffn: per block, whether it has a feed-forward sub-block (default: none).
        options: per-rule keyword options passed to :func:`build_mixer`.
    """

    rule = "stack"

    def __init__(
        self,
        d_model: int,
        layers: Sequence[str],
        ffn: Sequence[bool] | None = None,
        options: Mapping[str, Mapping] | None = None,
    ) -> None:
        super().__init__(d_model)
        if not layers:
            raise ValueError("layers: expected at least one block")
        ffn = tuple(ffn) if ffn is not None else (False,) * len(layers)
        if len(ffn) != len(layers):
            raise ValueError(f"ffn: expected {len(layers)} flags (one per layer), got {len(ffn)}")
        options = dict(options or {})
        self.layers, self.ffn_flags = tuple(layers), ffn
        self.norms = nn.ModuleList(nn.RMSNorm(d_model, eps=1e-6) for _ in layers)
        self.mixers = nn.ModuleList(
            build_mixer(rule, d_model, **options.get(rule, {})) for rule in layers
        )
        self.ffn_norms = nn.ModuleDict(
            {str(i): nn.RMSNorm(d_model, eps=1e-6) for i, f in enumerate(ffn) if f}
        )
        self.ffns = nn.ModuleDict({str(i): FeedForward(d_model) for i, f in enumerate(ffn) if f})
        self.final_norm = nn.RMSNorm(d_model, eps=1e-6)

    def state_shapes(self) -> StateShapes:
        shapes: StateShapes = {}
        for i, mixer in enumerate(self.mixers):
            for key, spec in mixer.state_shapes().items():
                shapes[(f"block{i}", *(key if isinstance(key, tuple) else (key,)))] = spec
        return shapes

    def _ffn(self, i: int, x: torch.Tensor) -> torch.Tensor:
        key = str(i)
        return x + self.ffns[key](self.ffn_norms[key](x)) if key in self.ffns else x

    def _forward(self, x, state, reset):
        new = {}
        for i, (norm, mixer) in enumerate(zip(self.norms, self.mixers, strict=True)):
            y, new[f"block{i}"] = mixer(norm(x), state[f"block{i}"], reset)
            x = self._ffn(i, x + y)
        return self.final_norm(x), TensorDict(new, batch_size=state.batch_size)

    def _step(self, x, state):
        new = {}
        for i, (norm, mixer) in enumerate(zip(self.norms, self.mixers, strict=True)):
            y, new[f"block{i}"] = mixer.step(norm(x), state[f"block{i}"])
            x = self._ffn(i, x + y)
        return self.final_norm(x), TensorDict(new, batch_size=state.batch_size)

    def extra_repr(self) -> str:
        return f"d_model={self.d_model}, layers={self.layers}, ffn={self.ffn_flags}"
