"""Mamba-2's state space dual (SSD) update rule, chunked and single-step.

Per batch row and head, with scalar decay ``A < 0`` and step size ``dt > 0``::

    h_t = exp(dt_t A) h_{t-1} + dt_t x_t B_t^T      (h in R^{P x N})
    y_t = h_t C_t + D x_t

This is the scalar-decay recurrence of :mod:`recat_rl.ops.decay_scan` with ``q = C``,
``k = B``, ``v = dt x`` and ``log a = dt A``. ``B`` and ``C`` come per head (``[.., H, N]``) or
per group of heads (``[.., G, N]``, ``G`` dividing ``H``: Mamba-2's ``n_groups``, head ``h``
reading group ``h // (H / G)``), which the torch kernel does not repeat. ``backend=`` picks the kernel
(:mod:`recat_rl.ops.backends`: ``"torch"``, ``"mamba_ssm"``, ``"fla"``; default: automatic).
The state is float32 (float64 for float64 input), ``y`` in the dtype of ``x``.

Examples:
    >>> import torch
    >>> Bsz, T, H, P, N = 2, 9, 3, 4, 8
    >>> x, dt = torch.randn(Bsz, T, H, P), torch.rand(Bsz, T, H)
    >>> A, D = -torch.rand(H), torch.ones(H)
    >>> B, C = torch.randn(Bsz, T, H, N), torch.randn(Bsz, T, H, N)
    >>> y, h = ssd_chunked(x, dt, A, B, C, D=D)
    >>> y.shape, h.shape
    (torch.Size([2, 9, 3, 4]), torch.Size([2, 3, 4, 8]))
    >>> y8, _ = ssd_step(x[:, 0], dt[:, 0], A, B[:, 0], C[:, 0], torch.zeros_like(h), D=D)
    >>> torch.allclose(y8, y[:, 0], atol=1e-6)
    True
"""

from __future__ import annotations

import torch

from recat_rl.ops._checks import check_chunk_size, check_shape
from recat_rl.ops.backends import fast_kernel
from recat_rl.ops.decay_scan import decay_scan_chunked, decay_scan_step


def _check_ssd(x, dt, A, D, time_axis: bool) -> None:
    lead = ("B", "T") if time_axis else ("B",)
    check_shape("x", x, (None,) * (len(lead) + 2), (*lead, "H", "P"))
    H = x.shape[-2]
    check_shape("dt", dt, tuple(x.shape[:-1]), (*lead, "H"))
    check_shape("A", A, (H,), ("H",))
    if D is not None:
        check_shape("D", D, (H,), ("H",))


def _skip(y: torch.Tensor, x: torch.Tensor, D: torch.Tensor | None) -> torch.Tensor:
    return y if D is None else y + (x * D.unsqueeze(-1)).to(y.dtype)


def ssd_chunked(
    x: torch.Tensor,
    dt: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    *,
    D: torch.Tensor | None = None,
    state: torch.Tensor | None = None,
    reset: torch.Tensor | None = None,
    chunk_size: int | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``x [B,T,H,P]``, ``dt [B,T,H]``, ``A [H]``, ``B, C [B,T,G,N]`` (``G`` dividing ``H``),
    ``D [H]``, ``state [B,H,P,N]``;
    ``chunk_size=None``: the kernel's own (the torch kernel's
    :data:`~recat_rl.ops._checks.TORCH_CHUNK_SIZE`, the fast backend's default)."""
    _check_ssd(x, dt, A, D, time_axis=True)
    check_chunk_size(chunk_size)  # before any kernel: a fast one would read 0 as its default
    fast = fast_kernel("mamba2", "chunked", backend, x)
    if fast is not None:
        return fast(x, dt, A, B, C, D=D, state=state, reset=reset, chunk_size=chunk_size)
    y, h = decay_scan_chunked(
        C, B, x * dt.unsqueeze(-1), dt * A, state=state, reset=reset, chunk_size=chunk_size
    )
    return _skip(y, x, D), h


def ssd_step(
    x: torch.Tensor,
    dt: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    state: torch.Tensor,
    *,
    D: torch.Tensor | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One step: ``x [B,H,P]``, ``dt [B,H]``, ``B, C [B,G,N]`` (``G`` dividing ``H``),
    ``state [B,H,P,N]``."""
    _check_ssd(x, dt, A, D, time_axis=False)
    fast = fast_kernel("mamba2", "step", backend, x)
    if fast is not None:
        return fast(x, dt, A, B, C, state, D=D)
    y, h = decay_scan_step(C, B, x * dt.unsqueeze(-1), dt * A, state)
    return _skip(y.to(x.dtype), x, D), h
