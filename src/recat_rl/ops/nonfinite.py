"""Non-finite inputs in the chunked scans: causality and episode isolation are kept.

A chunked scan mixes the steps of a chunk with matrix products, where a pair that the causal or
episode mask removes is still multiplied: ``0 * NaN = NaN`` would carry one bad step to every
step of its chunk, to earlier steps and to steps after the next reset. So the chunked kernels

1. find the bad steps (:func:`bad_steps`): per row, step and head, any non-finite input;
2. run on inputs where the bad steps are replaced by zeros (:func:`zero_bad`, a ``where``, not a
   product), so that every intermediate is finite;
3. set to NaN every output that a bad step reaches (:func:`reached_by`, :func:`poison`): the same
   row and head, the same episode, at or after the bad step; also everything a non-finite initial
   state reaches (its row and head, up to the first reset).

Outputs before a bad step and from the next reset on are then the clean run's (up to rounding
inside the chunk); they never depend on the bad value. Between the bad step and the reset the
chunked form is NaN throughout, where the step form may stay finite for some inputs (e.g. a
non-finite ``q`` only spoils its own step): the chunked form never hides a non-finite value.
A ``-inf`` log decay counts as non-finite.

:class:`FiniteInputs` does the three for a kernel; when every input and state is finite
(:func:`all_finite`: one ``aminmax`` per tensor and one host read per call, a device sync on
GPU; not under ``torch.compile`` or ``torch.func`` transforms, where a data-dependent branch
would break the graph or fail) it passes them through untouched and adds nothing to the
autograd graph.

Examples:
    >>> import torch
    >>> v = torch.ones(1, 6, 1, 2)
    >>> v[0, 2, 0, 0] = float("nan")
    >>> reset = torch.tensor([[False, False, False, False, True, False]])
    >>> bad = bad_steps(v)
    >>> reached_by(bad, reset)[0, :, 0].tolist()
    [False, False, True, True, False, False]
    >>> zero_bad(v, bad)[0, 2, 0].tolist()
    [0.0, 0.0]
"""

from __future__ import annotations

import torch


def bad_steps(*tensors: torch.Tensor) -> torch.Tensor:
    """``[B, T, H]`` bool: some entry of ``tensors`` (each ``[B, T, H, ...]``) is not finite."""
    bad = None
    for t in tensors:
        b = ~torch.isfinite(t)
        b = b.flatten(3).any(-1) if b.dim() > 3 else b
        bad = b if bad is None else bad | b
    return bad


def bad_state(*states: torch.Tensor) -> torch.Tensor:
    """``[B, H]`` bool: some entry of the initial ``states`` (each ``[B, H, ...]``) is not finite."""
    bad = None
    for s in states:
        b = ~torch.isfinite(s).flatten(2).all(-1)
        bad = b if bad is None else bad | b
    return bad


def all_finite(*tensors: torch.Tensor) -> bool:
    """Every entry of every tensor is finite: one ``aminmax`` per tensor and one host read.

    A tensor's smallest and largest entries are both finite only if every entry is (a NaN makes
    both NaN, an infinity one of them). Much cheaper on a CPU than a float64 sum, which
    converts the tensor first, and than an elementwise ``isfinite`` (a boolean temporary).

    Examples:
        >>> all_finite(torch.ones(3), torch.zeros(2, 2)), all_finite(torch.tensor([1.0, float("nan")]))
        (True, False)
    """
    ends = [torch.stack(torch.aminmax(t.detach())).double() for t in tensors if t.numel()]
    return not ends or bool(torch.cat(ends).isfinite().all())


def can_branch_on_data(*tensors: torch.Tensor) -> bool:
    """A kernel may read these tensors' values on the host to pick a path: not under
    ``torch.compile`` (a graph break) and none of them a ``torch.func`` (``vmap``, ``grad``)
    wrapped tensor (a data-dependent branch fails there).

    Examples:
        >>> can_branch_on_data(torch.ones(2))
        True
        >>> torch.func.vmap(lambda t: torch.tensor(can_branch_on_data(t)))(torch.ones(2, 3)).tolist()
        [False, False]
    """
    if torch.compiler.is_compiling():
        return False
    return not any(torch._C._functorch.is_functorch_wrapped_tensor(t) for t in tensors)


def _leading(mask: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return mask.view(*mask.shape, *(1,) * (t.dim() - mask.dim()))


def zero_bad(t: torch.Tensor, bad: torch.Tensor) -> torch.Tensor:
    """``t`` with the entries where ``bad`` (its leading dims: ``[B, T, H]`` steps or ``[B, H]``
    initial states) is true replaced by zeros."""
    return torch.where(_leading(bad, t), torch.zeros((), dtype=t.dtype, device=t.device), t)


def reached_by(
    bad: torch.Tensor, reset: torch.Tensor | None, state_bad: torch.Tensor | None = None
) -> torch.Tensor:
    """``[B, T, H]`` bool: a bad step ``s <= t`` of the same episode exists (or a bad initial
    state ``state_bad [B, H]`` and no reset in ``[0, t]``). Exact integer counting, no floats."""
    count = bad.long().cumsum(1)
    B, T, H = bad.shape
    if reset is None:
        reach = count > 0
        first_episode = torch.ones(B, T, 1, dtype=torch.bool, device=bad.device)
    else:
        idx = torch.arange(T, device=bad.device).expand(B, T)
        last = torch.where(reset, idx, -1).cummax(1).values  # latest reset at or before t
        before = torch.gather(count - bad.long(), 1, last.clamp(min=0)[..., None].expand(B, T, H))
        first_episode = (last < 0)[..., None]
        reach = torch.where(first_episode, count, count - before) > 0
    if state_bad is not None:
        reach = reach | (first_episode & state_bad[:, None, :])
    return reach


def poison(y: torch.Tensor, reach: torch.Tensor) -> torch.Tensor:
    """``y`` set to NaN where ``reach`` (its leading dims: ``[B, T, H]`` outputs or ``[B, H]``
    final states) is true."""
    nan = torch.full((), float("nan"), dtype=y.dtype, device=y.device)
    return torch.where(_leading(reach, y), nan, y)


class FiniteInputs:
    """The non-finite handling of one chunked call: ``inputs`` (each ``[B, T, H, ...]``) and the
    initial ``states`` (each ``[B, H, ...]``, or ``None``) with their bad entries zeroed, and
    :meth:`finish` to set to NaN what they reach.

    Examples:
        >>> import torch
        >>> x = torch.tensor([[[1.0], [float("inf")], [2.0]]])  # [B=1, T=3, H=1]
        >>> fin = FiniteInputs((x,), None, None)
        >>> fin.inputs[0].flatten().tolist()
        [1.0, 0.0, 2.0]
        >>> y, s = fin.finish(fin.inputs[0].cumsum(1), torch.zeros(1, 1))
        >>> y.flatten().tolist(), s.isnan().item()
        ([1.0, nan, nan], True)
    """

    def __init__(
        self,
        inputs: tuple[torch.Tensor, ...],
        states: tuple[torch.Tensor, ...] | None,
        reset: torch.Tensor | None,
    ) -> None:
        self.reset, self._given, self._bad = reset, tuple(inputs), None
        every = (*inputs, *(states or ()))
        self.clean = can_branch_on_data(*every) and all_finite(*every)
        if self.clean:  # the common case: no masking ops on the autograd graph
            self.inputs, self.states = tuple(inputs), None if states is None else tuple(states)
            return
        self.state_bad = None if states is None else bad_state(*states)
        self.inputs = tuple(zero_bad(t, self.bad) for t in inputs)
        self.states = None if states is None else tuple(zero_bad(s, self.state_bad) for s in states)

    @property
    def bad(self) -> torch.Tensor:
        """``[B, T, H]`` bool: the steps with a non-finite input (computed when first read; a
        clean call never needs it)."""
        if self._bad is None:
            self._bad = bad_steps(*self._given)
        return self._bad

    def finish(self, y: torch.Tensor, *final: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``y [B, T, H, ...]`` and the final states ``[B, H, ...]``, NaN where reached."""
        if self.clean:
            return (y, *final)
        reach = reached_by(self.bad, self.reset, self.state_bad)
        return (poison(y, reach), *(poison(s, reach[:, -1]) for s in final))
