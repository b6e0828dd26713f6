"""Mamba-3 (SISO) update rule, chunked and single-step (Lahoti et al. 2026).

Exponential-trapezoidal discretization with a complex state realised by rotating ``B`` and ``C``
by a data-dependent cumulative angle (the RoPE trick: the state stays real). Per row and head::

    phi_t   = phi_{t-1} + dt_t theta_t                       (angles, N/2 per head)
    B~_t    = R(phi_t) B_t,   C~_t = R(phi_t) C_t            (rotate channel pairs)
    alpha_t = exp(dt_t A),    gamma_t = lam_t dt_t,   beta_t = (1 - lam_t) dt_t alpha_t
    h_t     = alpha_t h_{t-1} + gamma_t x_t B~_t^T + beta_t x_{t-1} B~_{t-1}^T
    y_t     = h_t C~_t + D x_t

``lam in [0, 1]`` is the trapezoid gate (``lam = 1``: exponential Euler, Mamba-2's rule).
Since ``C~_t . B~_s = C_t^T R(phi_s - phi_t) B_s``, only relative angles matter.

The carried state is :class:`Mamba3State`: the ssm state, the cumulative angle and the previous
step's rotated ``B~`` and ``x`` (the trapezoid's left end). A reset zeroes all four.
The chunked form runs two scalar-decay scans (:mod:`recat_rl.ops.decay_scan`) with shared decay,
one for the ``gamma`` writes and one for the shifted ``beta`` writes, and sums them.

Examples:
    >>> import torch
    >>> Bsz, T, H, P, N = 2, 9, 3, 4, 8
    >>> x, dt, lam = torch.randn(Bsz, T, H, P), torch.rand(Bsz, T, H), torch.rand(Bsz, T, H)
    >>> B, C = torch.randn(Bsz, T, H, N), torch.randn(Bsz, T, H, N)
    >>> theta, A = torch.randn(Bsz, T, H, N // 2), -torch.rand(H)
    >>> y, s = mamba3_chunked(x, dt, A, B, C, lam, theta)
    >>> y.shape, s.ssm.shape, s.angle.shape
    (torch.Size([2, 9, 3, 4]), torch.Size([2, 3, 4, 8]), torch.Size([2, 3, 4]))
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from recat_rl.ops._checks import check_reset, check_shape
from recat_rl.ops.decay_scan import compute_dtype, decay_scan_chunked


class Mamba3State(NamedTuple):
    """``ssm [B,H,P,N]``, ``angle [B,H,N/2]``, ``prev_b [B,H,N]`` (rotated), ``prev_x [B,H,P]``."""

    ssm: torch.Tensor
    angle: torch.Tensor
    prev_b: torch.Tensor
    prev_x: torch.Tensor

    @classmethod
    def zeros(cls, batch: int, heads: int, head_dim: int, d_state: int, **kw) -> Mamba3State:
        z = torch.zeros
        return cls(
            z(batch, heads, head_dim, d_state, **kw),
            z(batch, heads, d_state // 2, **kw),
            z(batch, heads, d_state, **kw),
            z(batch, heads, head_dim, **kw),
        )


def rotate_pairs(u: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate channel pairs ``(u[..., 2i], u[..., 2i+1])`` by ``angle[..., i]``."""
    u1, u2 = u[..., 0::2], u[..., 1::2]
    cos, sin = angle.cos(), angle.sin()
    return torch.stack([u1 * cos - u2 * sin, u1 * sin + u2 * cos], dim=-1).flatten(-2)


def _check(x, dt, A, B, C, lam, theta, D, state, time_axis):
    lead = ("B", "T") if time_axis else ("B",)
    check_shape("x", x, (None,) * (len(lead) + 2), (*lead, "H", "P"))
    dims, P = tuple(x.shape[:-1]), x.shape[-1]
    check_shape("dt", dt, dims, (*lead, "H"))
    check_shape("lam", lam, dims, (*lead, "H"))
    check_shape("B", B, (*dims, None), (*lead, "H", "N"))
    N = B.shape[-1]
    if N % 2:
        raise ValueError(f"B: expected an even state size N for the rotation, got N={N}")
    check_shape("C", C, (*dims, N), (*lead, "H", "N"))
    check_shape("theta", theta, (*dims, N // 2), (*lead, "H", "N/2"))
    H = dims[-1]
    check_shape("A", A, (H,), ("H",))
    if D is not None:
        check_shape("D", D, (H,), ("H",))
    if state is not None:
        if not isinstance(state, Mamba3State):
            raise ValueError(f"state: expected a Mamba3State, got {type(state).__name__}")
        b = dims[0]
        for name, t, shape in zip(
            Mamba3State._fields,
            state,
            ((b, H, P, N), (b, H, N // 2), (b, H, N), (b, H, P)),
            strict=True,
        ):
            check_shape(f"state.{name}", t, shape)


def _coefficients(dt, A, lam):
    alpha_log = dt * A
    return alpha_log, lam * dt, (1 - lam) * dt * alpha_log.exp()


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle, 2 * math.pi)


def mamba3_step(
    x: torch.Tensor,
    dt: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    lam: torch.Tensor,
    theta: torch.Tensor,
    state: Mamba3State,
    *,
    D: torch.Tensor | None = None,
) -> tuple[torch.Tensor, Mamba3State]:
    """One step; shapes as in :func:`mamba3_chunked` without the time axis."""
    _check(x, dt, A, B, C, lam, theta, D, state, time_axis=False)
    cd = compute_dtype(x, state.ssm)
    x, dt, B, C, lam, theta = (t.to(cd) for t in (x, dt, B, C, lam, theta))
    angle = state.angle.to(cd) + dt.unsqueeze(-1) * theta
    Bt, Ct = rotate_pairs(B, angle), rotate_pairs(C, angle)
    alpha_log, gamma, beta = _coefficients(dt, A.to(cd), lam)
    h = state.ssm.to(cd) * alpha_log.exp()[..., None, None]
    h = h + (gamma.unsqueeze(-1) * x).unsqueeze(-1) * Bt.unsqueeze(-2)
    h = h + (beta.unsqueeze(-1) * state.prev_x.to(cd)).unsqueeze(-1) * state.prev_b.to(
        cd
    ).unsqueeze(-2)
    y = torch.einsum("bhpn,bhn->bhp", h, Ct)
    if D is not None:
        y = y + x * D.to(cd).unsqueeze(-1)
    sd = state.ssm.dtype
    new = Mamba3State(h.to(sd), _wrap(angle).to(sd), Bt.to(sd), x.to(sd))
    return y, new


def _segment_cumsum(
    inc: torch.Tensor, init: torch.Tensor, reset: torch.Tensor | None
) -> torch.Tensor:
    """``phi_t = phi_{t-1} + inc_t`` along dim 1, restarting from 0 at resets, from ``init`` else."""
    cs = inc.cumsum(1)
    if reset is None:
        return cs + init.unsqueeze(1)
    Bsz, T = reset.shape
    idx = torch.arange(T, device=inc.device).expand(Bsz, T)
    last = torch.where(reset, idx, -1).cummax(1).values  # index of the latest reset, -1 if none
    view = (Bsz, T) + (1,) * (inc.dim() - 2)
    base = torch.gather(cs - inc, 1, last.clamp(min=0).view(view).expand_as(cs))
    return torch.where((last >= 0).view(view), cs - base, cs + init.unsqueeze(1))


def mamba3_chunked(
    x: torch.Tensor,
    dt: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    lam: torch.Tensor,
    theta: torch.Tensor,
    *,
    D: torch.Tensor | None = None,
    state: Mamba3State | None = None,
    reset: torch.Tensor | None = None,
    chunk_size: int = 64,
) -> tuple[torch.Tensor, Mamba3State]:
    """``x [B,T,H,P]``, ``dt, lam [B,T,H]``, ``A, D [H]``, ``B, C [B,T,H,N]``, ``theta [B,T,H,N/2]``."""
    _check(x, dt, A, B, C, lam, theta, D, state, time_axis=True)
    Bsz, T, H, P = x.shape
    N = B.shape[-1]
    check_reset(reset, Bsz, T)
    out_dtype, cd = x.dtype, compute_dtype(x, B, C, dt)
    if state is None:
        state = Mamba3State.zeros(Bsz, H, P, N, dtype=cd, device=x.device)
    x, dt, B, C, lam, theta = (t.to(cd) for t in (x, dt, B, C, lam, theta))

    angle = _segment_cumsum(dt.unsqueeze(-1) * theta, state.angle.to(cd), reset)
    Bt, Ct = rotate_pairs(B, angle), rotate_pairs(C, angle)
    alpha_log, gamma, beta = _coefficients(dt, A.to(cd), lam)

    # the trapezoid's left end: the previous step's (x, B~), from the state at t=0, zero at resets
    prev_x = torch.cat([state.prev_x.to(cd).unsqueeze(1), x[:, :-1]], dim=1)
    prev_b = torch.cat([state.prev_b.to(cd).unsqueeze(1), Bt[:, :-1]], dim=1)
    if reset is not None:
        prev_x = prev_x.masked_fill(reset[..., None, None], 0.0)

    y1, h1 = decay_scan_chunked(
        Ct,
        Bt,
        gamma.unsqueeze(-1) * x,
        alpha_log,
        state=state.ssm.to(cd),
        reset=reset,
        chunk_size=chunk_size,
    )
    y2, h2 = decay_scan_chunked(
        Ct, prev_b, beta.unsqueeze(-1) * prev_x, alpha_log, reset=reset, chunk_size=chunk_size
    )
    y = y1 + y2
    if D is not None:
        y = y + x * D.to(cd).unsqueeze(-1)
    sd = state.ssm.dtype
    new = Mamba3State(
        (h1 + h2).to(sd), _wrap(angle[:, -1]).to(sd), Bt[:, -1].to(sd), x[:, -1].to(sd)
    )
    return y.to(out_dtype), new
