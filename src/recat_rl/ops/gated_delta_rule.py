"""Gated DeltaNet update rule (Yang, Kautz & Hatamizadeh, "Gated Delta Networks", ICLR 2025).

Per head, with a state ``S in R^{K x V}``, a scalar decay ``alpha_t = exp(log_alpha_t)`` and a
write strength ``beta_t in [0, 1]``::

    S_t = alpha_t (I - beta_t k_t k_t^T) S_{t-1} + beta_t k_t v_t^T
    o_t = scale * S_t^T q_t                      (read after the update at t)

``reset[b, t] = True`` zeroes the state before step ``t`` is written (a new episode starts at
``t``), i.e. ``alpha_t`` is forced to 0. The kernels assume ``q`` and ``k`` are already
L2-normalized (the mixers do it); with unnormalized keys the rule is still computed exactly but
``I - beta k k^T`` is no longer a contraction.

Chunked form (the WY / UT representation). Write ``S~_t = alpha_t S_{t-1}`` and the "new value"
``u_t = beta_t (v_t - S~_t^T k_t)``, so that ``S_t = S~_t + k_t u_t^T``. Inside a chunk of ``C``
steps that starts from ``S_0``, with ``G_t = sum_{s<=t} log_alpha_s`` (cumulative in the chunk)::

    S_t = e^{G_t} S_0 + sum_{j<=t} e^{G_t - G_j} k_j u_j^T
    (I + A) U = diag(beta) V - diag(beta e^G) K S_0,   A_tj = beta_t e^{G_t-G_j} k_t.k_j (j < t)

so ``U = U0 - W S_0`` with ``U0 = (I+A)^{-1} diag(beta) V`` and ``W = (I+A)^{-1} diag(beta e^G) K``
(one unit-lower-triangular solve per chunk, all chunks at once). Then::

    O     = scale * ((diag(e^G) Q - P W) S_0 + P U0),      P_tj = e^{G_t-G_j} q_t.k_j (j <= t)
    S_C   = (e^{G_C} I - Kd^T W) S_0 + Kd^T U0,            Kd_j = e^{G_C-G_j} k_j

and only this last ``K x K`` recurrence runs sequentially over chunks. Every exponent is a
difference ``G_t - G_j`` with ``t >= j`` (or ``G_t`` itself), so nothing overflows. Resets are
handled with episode masks instead of ``-inf`` decays: a pair ``(t, j)`` interacts only if both
lie in the same episode, and ``S_0`` reaches ``t`` only if no reset lies between the chunk start
and ``t``. All sums stay finite, and so do the gradients. Non-finite inputs are handled as in
:mod:`recat_rl.ops.nonfinite` (a bad step spoils only its own episode from that step on). The
state is float32 (float64 for float64 input), ``o`` in the dtype of ``q``
(:mod:`recat_rl.ops.precision`).

Examples:
    >>> import torch
    >>> import torch.nn.functional as F
    >>> B, T, H, K, V = 2, 10, 3, 4, 5
    >>> q, k = (F.normalize(torch.randn(B, T, H, K), dim=-1) for _ in range(2))
    >>> v = torch.randn(B, T, H, V)
    >>> log_alpha, beta = -torch.rand(B, T, H), torch.rand(B, T, H)
    >>> o, S = gated_delta_rule_chunked(q, k, v, log_alpha, beta, chunk_size=4)
    >>> o.shape, S.shape
    (torch.Size([2, 10, 3, 5]), torch.Size([2, 3, 4, 5]))
    >>> S1 = torch.zeros(B, H, K, V)
    >>> for t in range(T):
    ...     x_t = (z[:, t] for z in (q, k, v, log_alpha, beta))
    ...     o_t, S1 = gated_delta_rule_step(*x_t, S1)
    >>> torch.allclose(o[:, -1], o_t, atol=1e-5), torch.allclose(S, S1, atol=1e-5)
    (True, True)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from recat_rl.ops._checks import check_reset, check_shape, chunk_size_or_default, segment_ids
from recat_rl.ops.backends import fast_kernel
from recat_rl.ops.nonfinite import FiniteInputs
from recat_rl.ops.precision import compute_dtype


def to_chunks(x: torch.Tensor, chunk_size: int, dtype: torch.dtype) -> torch.Tensor:
    """``[B, T, H, *rest]`` -> ``[B, H, N, C, *rest]`` in ``dtype``, zero-padded to N*C steps."""
    B, T, H = x.shape[:3]
    n = -(-T // chunk_size)
    x = x.to(dtype).movedim(2, 1)  # [B, H, T, *rest]
    pad = [0, 0] * (x.dim() - 3) + [0, n * chunk_size - T]
    return F.pad(x, pad).reshape(B, H, n, chunk_size, *x.shape[3:])


def from_chunks(x: torch.Tensor, T: int, dtype: torch.dtype) -> torch.Tensor:
    """``[B, H, N, C, *rest]`` -> ``[B, T, H, *rest]`` in ``dtype`` (drops the padding)."""
    B, H, n, c = x.shape[:4]
    return x.reshape(B, H, n * c, *x.shape[4:])[:, :, :T].movedim(1, 2).to(dtype)


class EpisodeMasks:
    """Which steps of a chunk see each other, given the resets (all ``[B, 1, N, ...]``, bool).

    ``pair[..., t, j]``: ``j <= t`` in the same episode; ``from_start[..., t]``: the state at the
    chunk start reaches ``t``; ``to_end[..., j]``: step ``j`` reaches the chunk's last step;
    ``through[...]``: the state at the chunk start reaches the chunk end.
    """

    def __init__(self, reset: torch.Tensor | None, B: int, T: int, chunk_size: int, device):
        n = -(-T // chunk_size)
        seg = segment_ids(reset, B, T, device)
        seg = torch.cat([seg, seg[:, -1:].expand(B, n * chunk_size - T)], dim=1)
        seg = seg.reshape(B, 1, n, chunk_size)  # the head axis broadcasts
        start = torch.cat([seg.new_zeros(B, 1, 1), seg[:, :, :-1, -1]], dim=2)  # episode of S_0
        causal = torch.ones(chunk_size, chunk_size, dtype=torch.bool, device=device).tril()
        self.pair = (seg.unsqueeze(-1) == seg.unsqueeze(-2)) & causal
        self.from_start = seg == start.unsqueeze(-1)
        self.to_end = seg == seg[..., -1:]
        self.through = seg[..., -1] == start


def masked_exp(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``exp(x)`` where ``mask``, exactly 0 elsewhere (also in the gradient; no inf is formed)."""
    return torch.exp(x.masked_fill(~mask, float("-inf")))


def solve_unit_lower(A: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """``(I + A)^{-1} rhs`` for strictly lower-triangular ``A [..., C, C]``."""
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    return torch.linalg.solve_triangular(eye + A, rhs, upper=False, unitriangular=True)


def pass_states(
    S: torch.Tensor,
    QW: torch.Tensor,
    PU: torch.Tensor,
    M: torch.Tensor,
    KU: torch.Tensor,
    scale: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sequential part of a chunked delta rule, shared by both rules.

    Per chunk ``n`` (tensors ``[B, H, N, ...]``): ``O_n = scale * (QW_n S + PU_n)`` and
    ``S <- M_n S + KU_n``. Returns ``O [B, H, N, C, V]`` and the final ``S [B, H, K, V]``.
    """
    outs = []
    for n in range(QW.shape[2]):
        outs.append(scale * (QW[:, :, n] @ S + PU[:, :, n]))
        S = M[:, :, n] @ S + KU[:, :, n]
    return torch.stack(outs, dim=2), S


def _check_args(q, k, v, log_alpha, beta, state, lead: tuple[str, ...]) -> None:
    """Shapes ``[*lead, H, K]`` etc.; ``lead`` is ``("B", "T")`` (chunked) or ``("B",)`` (step)."""
    n = len(lead)
    check_shape("q", q, (None,) * (n + 2), (*lead, "H", "K"))
    *dims, H, K = q.shape
    check_shape("k", k, (*dims, H, K), (*lead, "H", "K"))
    check_shape("v", v, (*dims, H, None), (*lead, "H", "V"))
    check_shape("log_alpha", log_alpha, (*dims, H), (*lead, "H"))
    check_shape("beta", beta, (*dims, H), (*lead, "H"))
    if state is not None or n == 1:  # the step needs a state, the chunked form may start at 0
        check_shape("state", state, (dims[0], H, K, v.shape[-1]), ("B", "H", "K", "V"))


def gated_delta_rule_chunked(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    log_alpha: torch.Tensor,
    beta: torch.Tensor,
    *,
    state: torch.Tensor | None = None,
    reset: torch.Tensor | None = None,
    chunk_size: int | None = None,
    scale: float | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gated delta rule over a whole sequence, chunked (see the module docstring).

    Args:
        q, k: ``[B, T, H, K]``, L2-normalized over ``K``.
        v: ``[B, T, H, V]``.
        log_alpha: ``[B, T, H]``, ``<= 0`` (log of the decay).
        beta: ``[B, T, H]`` in ``[0, 1]``.
        state: initial state ``[B, H, K, V]`` (zero if ``None``).
        reset: bool ``[B, T]``; the state is zeroed before step ``t`` where true.
        chunk_size: steps per chunk; ``T`` need not be a multiple of it (``None``: the
            kernel's own, :data:`~recat_rl.ops._checks.TORCH_CHUNK_SIZE` for torch).
        scale: output scale, default ``K ** -0.5``.
        backend: the kernel (:mod:`recat_rl.ops.backends`: ``"torch"``, ``"fla"``; default
            automatic).

    Returns:
        ``o [B, T, H, V]`` in the input dtype and the final state ``[B, H, K, V]`` in float32
        (float64 for float64 inputs).
    """
    _check_args(q, k, v, log_alpha, beta, state, ("B", "T"))
    B, T, H, K = q.shape
    V = v.shape[-1]
    check_reset(reset, B, T)
    torch_chunk = chunk_size_or_default(chunk_size, T)
    fast = fast_kernel("gated_deltanet", "chunked", backend, q)
    if fast is not None:
        return fast(
            q, k, v, log_alpha, beta, state=state, reset=reset, chunk_size=chunk_size, scale=scale
        )
    dtype = q.dtype
    ct = compute_dtype(q, k, v, log_alpha, beta, *(() if state is None else (state,)))
    scale = K**-0.5 if scale is None else scale
    fin = FiniteInputs((q, k, v, log_alpha, beta), None if state is None else (state,), reset)
    S = q.new_zeros(B, H, K, V, dtype=ct) if state is None else fin.states[0].to(ct)
    q, k, v, la, b = (to_chunks(x, torch_chunk, ct) for x in fin.inputs)
    m = EpisodeMasks(reset, B, T, torch_chunk, q.device)

    G = la.cumsum(-1)  # [B, H, N, C]
    D = masked_exp(G.unsqueeze(-1) - G.unsqueeze(-2), m.pair)  # e^{G_t - G_j}, j <= t
    A = (b.unsqueeze(-1) * (k @ k.transpose(-1, -2)) * D).tril(-1)
    rhs = torch.cat([b.unsqueeze(-1) * v, (b * masked_exp(G, m.from_start)).unsqueeze(-1) * k], -1)
    U0, W = solve_unit_lower(A, rhs).split([V, K], dim=-1)

    P = (q @ k.transpose(-1, -2)) * D
    QW = masked_exp(G, m.from_start).unsqueeze(-1) * q - P @ W
    Kd = masked_exp(G[..., -1:] - G, m.to_end).unsqueeze(-1) * k
    eye = torch.eye(K, dtype=ct, device=q.device)
    M = masked_exp(G[..., -1], m.through)[..., None, None] * eye - Kd.transpose(-1, -2) @ W
    o, S = pass_states(S, QW, P @ U0, M, Kd.transpose(-1, -2) @ U0, scale)
    o, S = fin.finish(from_chunks(o, T, ct), S)
    return o.to(dtype), S


def gated_delta_rule_step(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    log_alpha: torch.Tensor,
    beta: torch.Tensor,
    state: torch.Tensor,
    *,
    scale: float | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One step of the gated delta rule: ``q, k [B, H, K]``, ``v [B, H, V]``, ``log_alpha, beta
    [B, H]``, ``state [B, H, K, V]`` -> ``(o [B, H, V], new state)``.

    ``S~ = alpha S``, ``u = beta (v - S~^T k)``, ``S' = S~ + k u^T``, ``o = scale S'^T q``;
    ``q``, ``k`` L2-normalized.
    """
    _check_args(q, k, v, log_alpha, beta, state, ("B",))
    fast = fast_kernel("gated_deltanet", "step", backend, q)
    if fast is not None:
        return fast(q, k, v, log_alpha, beta, state, scale=scale)
    K = q.shape[-1]
    dtype, ct = q.dtype, compute_dtype(q, k, v, log_alpha, beta, state)
    scale = K**-0.5 if scale is None else scale
    q, k, v, la, b = (x.to(ct) for x in (q, k, v, log_alpha, beta))
    S = la.exp()[..., None, None] * state.to(ct)
    u = b.unsqueeze(-1) * (v - torch.linalg.vecdot(S, k.unsqueeze(-1), dim=-2))  # S~^T k
    S = torch.addcmul(S, k.unsqueeze(-1), u.unsqueeze(-2))
    o = scale * torch.linalg.vecdot(S, q.unsqueeze(-1), dim=-2)
    return o.to(dtype), S
