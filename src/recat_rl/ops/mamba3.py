"""Mamba-3 (SISO) update rule as in the official module, chunked and single-step.

This is the rule of ``state-spaces/mamba``'s ``mamba_ssm/modules/mamba3.py`` (Lahoti et al.
2026) with its SISO kernel: exponential-trapezoidal discretization, a per-token data-dependent
decay and a complex state realised by rotating ``B`` and ``C`` (the RoPE trick: the state stays
real). The inputs are the official kernel's (pre-activation ``trap`` and ``angles``), so a fast
kernel takes them unchanged. Per row and head, with ``S <= N/2`` rotated channel pairs::

    theta_t = pi tanh(angles_t)                             (bounded rate, S angles)
    phi_t   = (phi_{t-1} + dt_t theta_t) mod 2 pi           (cumulative angle, in [-pi, pi))
    B~_t    = R(phi_t) B_t,   C~_t = R(phi_t) C_t           (pairs (2i, 2i+1), i < S, rotated)
    lam_t   = sigmoid(trap_t)                               (trapezoid gate)
    alpha_t = exp(A_t dt_t),  gamma_t = lam_t dt_t,  beta_t = (1 - lam_t) dt_t alpha_t
    h_t     = alpha_t h_{t-1} + beta_t x_{t-1} B~_{t-1}^T + gamma_t x_t B~_t^T
    y_t     = h_t C~_t + D x_t

``A_t < 0`` is per token (the official ``-max(heavy_tail(dd_A), A_floor)``, computed by the
mixer), ``dt_t > 0``; ``B``, ``C`` come normalised and with their bias added. Only relative
angles reach ``y``: ``C~_t . B~_s = C_t^T R(phi_s - phi_t) B_s``.

The carried state is :class:`Mamba3State`: the ssm state, the cumulative angle and the previous
step's rotated ``B~`` and ``x`` (the trapezoid's left end). A reset zeroes all four.

The chunked form is one scalar-decay scan (:mod:`recat_rl.ops.decay_scan`). With
``s_t = (1 - lam_{t+1}) dt_{t+1}`` (0 at the last step), ``h'_t = h_t + s_t x_t B~_t^T`` obeys
``h'_t = alpha_t h'_{t-1} + (gamma_t + s_t) x_t B~_t^T``, so
``y_t = h'_t C~_t - s_t (C_t . B_t) x_t + D x_t``, and the scan starts from
``h_{-1} + (1 - lam_0) dt_0 x_{-1} B~_{-1}^T``. Before a reset ``s_t`` needs no mask: the scan
never carries ``h'`` across the reset, and the step's own term cancels.

The rates ``theta_t``, the increments ``dt_t theta_t`` and the cumulative angle are computed in
float64 and reduced mod 2 pi before the rotation, so that the chunked angle is one float32
rounding off whatever the length (an unwrapped float32 cumsum drifts by 1e-4 rad at T=4096;
float32 rates alone, a random walk of their roundings, 1e-5 rad at T=16,384). The state carries
the angle as a float32 pair, ``angle`` and its rounding error ``angle_lo`` (:func:`split_angle`),
so the step adds in float64 from the exact angle and rounds only what it rotates with, as the
chunked form does: with one float32 angle per step those roundings made a random walk of the
carried frame (5e-6 rad after 4,096 steps), which ``y`` never saw (only relative angles reach
it) but the raw states did. On the same inputs chunked and step now carry the same angle to
about 1e-12 rad. For the same reason the layer projects ``dt`` and ``angles`` in float64 (its
two forms' float32 products round differently, and the angle would sum that), which this
kernel accepts (below).

The state and the angle are float32 (float64 for float64 input), ``y`` in the dtype of ``x``
(:mod:`recat_rl.ops.precision`); ``dt`` and ``angles`` may come in float64 with the rest in
float32: they then give the cumulative angle their precision and set no other dtype (the
layer computes them so, :class:`~recat_rl.nn.mixers.mamba3.Mamba3`). Non-finite inputs as in
:mod:`recat_rl.ops.nonfinite`.

Examples:
    >>> import torch
    >>> Bsz, T, H, P, N, S = 2, 9, 3, 4, 8, 2
    >>> x, dt = torch.randn(Bsz, T, H, P), torch.rand(Bsz, T, H)
    >>> A, trap = -torch.rand(Bsz, T, H), torch.randn(Bsz, T, H)
    >>> B, C = torch.randn(Bsz, T, H, N), torch.randn(Bsz, T, H, N)
    >>> angles = torch.randn(Bsz, T, H, S)
    >>> y, s = mamba3_chunked(x, dt, A, B, C, trap, angles)
    >>> y.shape, s.ssm.shape, s.angle.shape
    (torch.Size([2, 9, 3, 4]), torch.Size([2, 3, 4, 8]), torch.Size([2, 3, 2]))
    >>> s1 = Mamba3State.zeros(Bsz, H, P, N, S)
    >>> for t in range(T):
    ...     y1, s1 = mamba3_step(*(z[:, t] for z in (x, dt, A, B, C, trap, angles)), s1)
    >>> torch.allclose(y1, y[:, -1], atol=1e-5), torch.allclose(s1.ssm, s.ssm, atol=1e-5)
    (True, True)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from recat_rl.ops._checks import check_reset, check_shape, chunk_size_or_default
from recat_rl.ops.backends import fast_kernel
from recat_rl.ops.decay_scan import decay_scan_finite
from recat_rl.ops.nonfinite import FiniteInputs
from recat_rl.ops.precision import compute_dtype

TWO_PI = 2 * math.pi


class Mamba3State(NamedTuple):
    """``ssm [B,H,P,N]``, ``angle [B,H,S]``, ``prev_b [B,H,N]`` (rotated), ``prev_x [B,H,P]``,
    ``angle_lo [B,H,S]``.

    The official module's ``(ssm_state, angle_dt_state, k_state, v_state)``, same layouts, and
    ``angle_lo``: the rounding error of the stored ``angle`` (``angle + angle_lo`` is the
    cumulative angle to float64 precision, a double-float pair), so that a step carries the
    angle without a float32 rounding per step and the state stays float32 (a float64 angle
    would not run on every device).
    """

    ssm: torch.Tensor
    angle: torch.Tensor
    prev_b: torch.Tensor
    prev_x: torch.Tensor
    angle_lo: torch.Tensor

    @classmethod
    def zeros(
        cls, batch: int, heads: int, head_dim: int, d_state: int, num_angles: int, **kw
    ) -> Mamba3State:
        """The zero (fresh) state; ``kw`` go to ``torch.zeros`` (``dtype``, ``device``)."""
        z = torch.zeros
        return cls(
            z(batch, heads, head_dim, d_state, **kw),
            z(batch, heads, num_angles, **kw),
            z(batch, heads, d_state, **kw),
            z(batch, heads, head_dim, **kw),
            z(batch, heads, num_angles, **kw),
        )

    def angle64(self) -> torch.Tensor:
        """The cumulative angle in float64: ``angle + angle_lo``."""
        return self.angle.double() + self.angle_lo.double()


def rotate_pairs(u: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate ``(u[..., 2i], u[..., 2i+1])`` by ``angle[..., i]`` for ``i < S``; the channels
    from ``2S`` on are returned unchanged (``angle [..., S]``, ``S <= N/2``)."""
    r = 2 * angle.shape[-1]
    u1, u2 = u[..., 0:r:2], u[..., 1:r:2]
    cos, sin = angle.cos(), angle.sin()
    rotated = torch.stack([u1 * cos - u2 * sin, u1 * sin + u2 * cos], dim=-1).flatten(-2)
    return torch.cat([rotated, u[..., r:]], dim=-1)


def split_angle(angle: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """A float64 ``angle`` as the pair ``(hi, lo)`` in ``dtype``: ``hi`` its rounding, ``lo`` the
    rounding of what ``hi`` misses (``hi + lo`` is ``angle`` to about 1e-14 rad for float32)."""
    hi = angle.to(dtype)
    return hi, (angle - hi.double()).to(dtype)


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """``angle`` reduced mod 2 pi to ``[-pi, pi)`` (the official kernels use ``[0, 2 pi)``; any
    representative gives the same rotation, and the smaller magnitude halves the float32
    rounding of the stored angle). Use float64 input: 2 pi is then exact to 1e-16."""
    return angle - TWO_PI * torch.floor(angle / TWO_PI + 0.5)


def _check(x, dt, A, B, C, trap, angles, D, state, time_axis):
    lead = ("B", "T") if time_axis else ("B",)
    check_shape("x", x, (None,) * (len(lead) + 2), (*lead, "H", "P"))
    dims, P = tuple(x.shape[:-1]), x.shape[-1]
    check_shape("dt", dt, dims, (*lead, "H"))
    check_shape("A", A, dims, (*lead, "H"))
    check_shape("trap", trap, dims, (*lead, "H"))
    check_shape("B", B, (*dims, None), (*lead, "H", "N"))
    N = B.shape[-1]
    check_shape("C", C, (*dims, N), (*lead, "H", "N"))
    check_shape("angles", angles, (*dims, None), (*lead, "H", "S"))
    S = angles.shape[-1]
    if not 1 <= S <= N // 2:
        raise ValueError(f"angles: expected 1 <= S <= N/2 = {N // 2} rotation angles, got S={S}")
    H = dims[-1]
    if D is not None:
        check_shape("D", D, (H,), ("H",))
    if state is not None or not time_axis:  # the step needs a state, the chunked form may not
        if not isinstance(state, Mamba3State):
            raise ValueError(f"state: expected a Mamba3State, got {type(state).__name__}")
        b = dims[0]
        shapes = ((b, H, P, N), (b, H, S), (b, H, N), (b, H, P), (b, H, S))
        for name, t, shape in zip(Mamba3State._fields, state, shapes, strict=True):
            check_shape(f"state.{name}", t, shape)


def mamba3_step(
    x: torch.Tensor,
    dt: torch.Tensor,
    A: torch.Tensor,
    B: torch.Tensor,
    C: torch.Tensor,
    trap: torch.Tensor,
    angles: torch.Tensor,
    state: Mamba3State,
    *,
    D: torch.Tensor | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, Mamba3State]:
    """One step: ``x [B,H,P]``, ``dt, A, trap [B,H]``, ``B, C [B,H,N]``, ``angles [B,H,S]``.

    Returns ``y [B,H,P]`` in the dtype of ``x`` and the new state in float32 (float64 for float64
    input or state). ``backend``: see :mod:`recat_rl.ops.backends` (``"torch"``, ``"mamba_ssm"``).
    """
    _check(x, dt, A, B, C, trap, angles, D, state, time_axis=False)
    fast = fast_kernel("mamba3", "step", backend, x)
    if fast is not None:
        return fast(x, dt, A, B, C, trap, angles, state, D=D)
    cd = compute_dtype(x, A, B, C, trap, *state)  # dt, angles: the angle's precision only
    inc = dt.double().unsqueeze(-1) * math.pi * angles.double().tanh()
    xs, dt, A, B, C, trap = (t.to(cd) for t in (x, dt, A, B, C, trap))
    angle, angle_lo = split_angle(wrap_angle(state.angle64() + inc), cd)  # carried exactly
    Bt, Ct = rotate_pairs(B, angle), rotate_pairs(C, angle)
    lam, alpha = torch.sigmoid(trap), (A * dt).exp()
    gamma, beta = lam * dt, (1 - lam) * dt * alpha
    h = state.ssm.to(cd) * alpha[..., None, None]
    h = h + (beta[..., None] * state.prev_x.to(cd))[..., None] * state.prev_b.to(cd)[..., None, :]
    h = h + (gamma[..., None] * xs)[..., None] * Bt[..., None, :]
    y = torch.linalg.vecdot(h, Ct.unsqueeze(-2))  # h C~
    if D is not None:
        y = y + xs * D.to(cd)[..., None]
    return y.to(x.dtype), Mamba3State(h, angle, Bt, xs, angle_lo)


def _segment_cumsum(inc: torch.Tensor, init: torch.Tensor, reset: torch.Tensor | None):
    """``phi_t = phi_{t-1} + inc_t`` along dim 1, from 0 at resets, from ``init`` before them."""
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
    trap: torch.Tensor,
    angles: torch.Tensor,
    *,
    D: torch.Tensor | None = None,
    state: Mamba3State | None = None,
    reset: torch.Tensor | None = None,
    chunk_size: int | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, Mamba3State]:
    """Whole sequence: ``x [B,T,H,P]``, ``dt, A, trap [B,T,H]``, ``B, C [B,T,H,N]``,
    ``angles [B,T,H,S]``, ``D [H]``, ``state`` a :class:`Mamba3State` (zero if ``None``),
    ``reset [B,T]`` bool, ``chunk_size`` steps per chunk (``None``: the kernel's own).

    Returns ``y [B,T,H,P]`` in the dtype of ``x`` and the final state (float32, or float64).
    """
    _check(x, dt, A, B, C, trap, angles, D, state, time_axis=True)
    Bsz, T, H, P = x.shape
    N, S = B.shape[-1], angles.shape[-1]
    check_reset(reset, Bsz, T)
    torch_chunk = chunk_size_or_default(chunk_size, T)  # checked before any kernel runs
    fast = fast_kernel("mamba3", "chunked", backend, x)
    if fast is not None:
        kw = dict(D=D, state=state, reset=reset, chunk_size=chunk_size)
        return fast(x, dt, A, B, C, trap, angles, **kw)
    cd = compute_dtype(x, A, B, C, trap, *(() if state is None else state))
    # gates first: a saturated pre-activation (+-inf) is a valid input, NaN is not
    lam, theta = torch.sigmoid(trap.to(cd)), math.pi * angles.double().tanh()
    fin = FiniteInputs((x, dt, A, B, C, lam, theta), state, reset)
    if state is None:
        state = Mamba3State.zeros(Bsz, H, P, N, S, dtype=cd, device=x.device)
    else:
        state = Mamba3State(*(s.to(cd) for s in fin.states))
    inc = fin.inputs[1].double().unsqueeze(-1) * fin.inputs[-1]  # dt theta, from dt as given
    xs, dt, A, B, C, lam = (t.to(cd) for t in fin.inputs[:-1])

    phi = wrap_angle(_segment_cumsum(inc, state.angle64(), reset))
    angle = phi.to(cd)
    Bt, Ct = rotate_pairs(B, angle), rotate_pairs(C, angle)
    ahead = (1 - lam[:, 1:]) * dt[:, 1:]  # (1 - lam_{t+1}) dt_{t+1}
    ahead = torch.cat([ahead, ahead.new_zeros(Bsz, 1, H)], dim=1)
    left = ((1 - lam[:, 0]) * dt[:, 0])[..., None, None]
    h0 = state.ssm + left * state.prev_x[..., None] * state.prev_b[..., None, :]

    y, h = decay_scan_finite(
        Ct,
        Bt,
        (lam * dt + ahead)[..., None] * xs,
        A * dt,
        state=h0,
        reset=reset,
        chunk_size=torch_chunk,
    )
    y = y - (ahead * (C * B).sum(-1))[..., None] * xs
    if D is not None:
        y = y + xs * D.to(cd)[..., None]
    last, last_lo = split_angle(phi[:, -1], cd)
    y, *new = fin.finish(y, h, last, Bt[:, -1], xs[:, -1], last_lo)
    return y.to(x.dtype), Mamba3State(*new)
