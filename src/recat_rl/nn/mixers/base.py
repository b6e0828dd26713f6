"""The contract every sequence mixer (memory update rule) implements.

A mixer maps ``x [B, T, D] -> y [B, T, D]`` causally and carries a recurrent state:

* ``forward(x, state=None, reset=None) -> (y, state)``: whole sequence, chunked parallel scan.
  ``reset[b, t] = True`` starts a new episode at ``t``: the output from ``t`` on is exactly what
  a fresh (zero) state started at ``t`` gives.
* ``step(x [B, D], state) -> (y [B, D], state)``: one step.
* ``init_state(batch_size) -> TensorDict``: the zero state, float32 unless asked otherwise.

Subclasses declare ``state_shapes()`` (per-row shape and dtype of every state entry) and
implement ``_forward`` / ``_step`` on checked inputs; this base class does all checking so that
bad input fails the same way for every rule.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import torch
from tensordict import TensorDict
from torch import nn

from recat_rl.ops._checks import check_reset, check_shape

StateKey = str | tuple[str, ...]
StateShapes = dict[StateKey, tuple[tuple[int, ...], torch.dtype | None]]


def _as_tuple(key: StateKey) -> tuple[str, ...]:
    return key if isinstance(key, tuple) else (key,)


def _check_input(x: torch.Tensor) -> None:
    """Refuse what no rule computes: a non-float input, and an empty batch or sequence."""
    if not x.is_floating_point():
        raise ValueError(
            f"x: expected a floating-point tensor (bf16, fp16, fp32, fp64), got {x.dtype}"
        )
    if x.numel() == 0:
        raise ValueError(f"x: expected at least one row and one step, got shape {list(x.shape)}")


class Mixer(nn.Module, abc.ABC):
    """Base class of the memory mixers; see the module docstring for the contract."""

    rule: str = "abstract"
    #: the int constructor option that scales the parameter count (used by ``match_width``)
    width_option: str = "d_inner"

    #: example constructor options by model width ``{d_model: options}``: a layout that builds
    #: at that width (the width option then matched to a parameter budget where one is given).
    #: The mixer contract tests, ``recat-rl rules``, the PPO example and the benchmarks build
    #: every rule with :meth:`example_options_at`, so a new rule declares them here and nowhere
    #: else.
    example_options: ClassVar[dict[int, dict[str, Any]]] = {}

    @classmethod
    def example_options_at(cls, d_model: int) -> dict[str, Any]:
        """The :attr:`example_options` of the largest width not above ``d_model`` (of the
        smallest width when ``d_model`` is below them all), as a new dict.

        Examples:
            >>> from recat_rl.nn import mixer_class
            >>> Mamba2 = mixer_class("mamba2")
            >>> Mamba2.example_options_at(32), Mamba2.example_options_at(1024)
            ({'d_state': 16, 'head_dim': 8}, {'d_state': 64, 'head_dim': 64})
        """
        if not cls.example_options:
            raise ValueError(f"{cls.__name__}: declares no example_options {{d_model: options}}")
        widths = sorted(cls.example_options)
        width = max((w for w in widths if w <= d_model), default=widths[0])
        return dict(cls.example_options[width])

    @classmethod
    def width_values(cls, d_model: int, options: dict) -> list[int]:
        """Candidate values of :attr:`width_option` for parameter matching."""
        return list(range(1, 4 * d_model + 1))

    def __init__(self, d_model: int) -> None:
        super().__init__()
        if d_model < 1:
            raise ValueError(f"d_model: expected a positive int, got {d_model}")
        self.d_model = d_model

    # -- to implement -------------------------------------------------------------------
    @abc.abstractmethod
    def state_shapes(self) -> StateShapes:
        """Per-row shape of every state entry, and its dtype (``None``: the float state dtype)."""

    @abc.abstractmethod
    def _forward(
        self, x: torch.Tensor, state: TensorDict, reset: torch.Tensor | None
    ) -> tuple[torch.Tensor, TensorDict]: ...

    @abc.abstractmethod
    def _step(self, x: torch.Tensor, state: TensorDict) -> tuple[torch.Tensor, TensorDict]: ...

    # -- public contract ----------------------------------------------------------------
    def init_state(
        self,
        batch_size: int,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> TensorDict:
        """The zero state for ``batch_size`` rows (float entries in ``dtype``, default float32)."""
        if device is None:
            device = next(self.parameters()).device
        fdtype = torch.float32 if dtype is None else dtype
        return TensorDict(
            {
                k: torch.zeros(
                    batch_size, *shape, dtype=fdtype if dt is None else dt, device=device
                )
                for k, (shape, dt) in self.state_shapes().items()
            },
            batch_size=[batch_size],
            device=device,
        )

    def check_state(self, state: TensorDict, batch_size: int) -> None:
        """Raise ``ValueError`` unless ``state`` has exactly this mixer's entries and shapes."""
        if not isinstance(state, TensorDict):
            raise ValueError(
                f"state: expected a TensorDict from {self.rule}.init_state, got {type(state)}"
            )
        expected = {_as_tuple(k): shape for k, (shape, _) in self.state_shapes().items()}
        got = {_as_tuple(k) for k in state.keys(include_nested=True, leaves_only=True)}
        if got != set(expected):
            raise ValueError(
                f"state: expected the entries {sorted(expected)} of a {self.rule} mixer, "
                f"got {sorted(got)}"
            )
        for k, shape in expected.items():
            check_shape(f"state[{'/'.join(k)!r}]", state[k], (batch_size, *shape))

    def forward(
        self,
        x: torch.Tensor,
        state: TensorDict | None = None,
        reset: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, TensorDict]:
        check_shape("x", x, (None, None, self.d_model), ("B", "T", "D"))
        _check_input(x)
        B, T, _ = x.shape
        check_reset(reset, B, T)
        if state is None:
            state = self.init_state(B, device=x.device, dtype=self._state_dtype(x))
        else:
            self.check_state(state, B)
        return self._forward(x, state, reset)

    def step(self, x: torch.Tensor, state: TensorDict) -> tuple[torch.Tensor, TensorDict]:
        check_shape("x", x, (None, self.d_model), ("B", "D"))
        _check_input(x)
        self.check_state(state, x.shape[0])
        return self._step(x, state)

    def step_entries(
        self, x: torch.Tensor, state: dict[StateKey, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[StateKey, torch.Tensor]]:
        """``step`` on a plain dict of state entries (keys as in :meth:`state_shapes`), unchecked.

        The per-step hot path of :class:`~recat_rl.modules.memory_cell.MemoryCell`, which checks
        the entries itself; it saves building TensorDicts. Rules override it with their step
        (and define ``_step`` through it); the default wraps ``_step``.
        """
        td = TensorDict({_as_tuple(k): v for k, v in state.items()}, batch_size=[x.shape[0]])
        y, new = self._step(x, td)
        return y, {k: new[k] for k in state}

    @staticmethod
    def _state_dtype(x: torch.Tensor) -> torch.dtype:
        """States accumulate in float32 unless the input is float64."""
        return torch.float64 if x.dtype == torch.float64 else torch.float32

    def extra_repr(self) -> str:
        return f"rule={self.rule}, d_model={self.d_model}"
