"""Gated DeltaNet-2 update rule (Hatamizadeh et al. 2026, "Decoupling Erase and Write").

Per head, with a state ``S in R^{K x V}``, a channel-wise erase gate ``b_t in [0, 1]^K``, a
channel-wise write gate ``w_t in [0, 1]^V`` and a per-key-channel log decay ``g_t <= 0`` (``K``)::

    S_t = (I - k_t (b_t * k_t)^T) Diag(exp(g_t)) S_{t-1} + k_t (w_t * v_t)^T
    o_t = scale * S_t^T q_t                      (read after the update at t)

With ``b = w = beta`` (broadcast) and ``g`` equal across channels it is the gated delta rule of
:mod:`recat_rl.ops.gated_delta_rule`. ``reset[b, t] = True`` zeroes the state before step ``t`` is
written (the decay at ``t`` forced to 0). ``q`` and ``k`` are assumed L2-normalized (the mixers
do it).

Chunked form. With ``S~_t = Diag(e^{g_t}) S_{t-1}`` and ``u_t = w_t*v_t - S~_t^T (b_t*k_t)``,
``S_t = S~_t + k_t u_t^T``. Inside a chunk starting from ``S_0``, with the per-channel cumulative
decay ``Gam_t = sum_{s<=t} g_s`` (a ``K``-vector) and ``E_tj = exp(Gam_t - Gam_j)`` for ``j <= t``::

    S_t = Diag(e^{Gam_t}) S_0 + sum_{j<=t} Diag(E_tj) k_j u_j^T
    (I + A) U = (w*V) - (e^Gam * b * K) S_0,       A_tj = (b_t*k_t)^T Diag(E_tj) k_j   (j < t)
    O   = scale * ((e^Gam * Q - P W) S_0 + P U0),  P_tj = q_t^T Diag(E_tj) k_j         (j <= t)
    S_C = (Diag(e^{Gam_C}) - Kd^T W) S_0 + Kd^T U0,   Kd_j = e^{Gam_C - Gam_j} * k_j

with ``U0 = (I+A)^{-1} (w*V)`` and ``W = (I+A)^{-1} (e^Gam * b * K)``. As in Kimi Delta Attention
the decay is per key channel, so ``A`` and ``P`` are not plain matmuls. :func:`decayed_scores`
forms them as one matmul of ``x_t e^{Gam_t}`` and ``k_j e^{-Gam_j}`` when every chunk's
cumulative decay stays within :data:`FACTORED_RANGE` (both factors then finite and normal in
float32: the usual case); otherwise in row blocks of ``SUB_BLOCK`` steps, pairwise inside a
diagonal block and as one matmul below it, split at the step ``r`` before the block:
``Gam_t - Gam_j = (Gam_t - Gam_r) + (Gam_r - Gam_j)``, where every exponent is a difference
``Gam_i - Gam_j`` with ``i >= j``. Either way nothing overflows however strong the decay (the
decay must be ``<= 0``). Resets use the same episode masks as the gated delta rule,
so sums and gradients stay finite; non-finite inputs are handled as there
(:mod:`recat_rl.ops.nonfinite`), and so are the dtypes (:mod:`recat_rl.ops.precision`).

Examples:
    >>> import torch
    >>> import torch.nn.functional as F
    >>> B, T, H, K, V = 2, 10, 3, 4, 5
    >>> q, k = (F.normalize(torch.randn(B, T, H, K), dim=-1) for _ in range(2))
    >>> v = torch.randn(B, T, H, V)
    >>> g, b, w = -torch.rand(B, T, H, K), torch.rand(B, T, H, K), torch.rand(B, T, H, V)
    >>> o, S = gated_delta_rule2_chunked(q, k, v, g, b, w, chunk_size=4)
    >>> o.shape, S.shape
    (torch.Size([2, 10, 3, 5]), torch.Size([2, 3, 4, 5]))
    >>> S1 = torch.zeros(B, H, K, V)
    >>> for t in range(T):
    ...     x_t = (z[:, t] for z in (q, k, v, g, b, w))
    ...     o_t, S1 = gated_delta_rule2_step(*x_t, S1)
    >>> torch.allclose(o[:, -1], o_t, atol=1e-5), torch.allclose(S, S1, atol=1e-5)
    (True, True)
"""

from __future__ import annotations

import torch

from recat_rl.ops._checks import check_reset, check_shape, chunk_size_or_default
from recat_rl.ops.backends import fast_kernel
from recat_rl.ops.gated_delta_rule import (
    EpisodeMasks,
    from_chunks,
    masked_exp,
    pass_states,
    solve_unit_lower,
    to_chunks,
)
from recat_rl.ops.nonfinite import FiniteInputs, can_branch_on_data
from recat_rl.ops.precision import compute_dtype

SUB_BLOCK = 8  # rows per block of decayed_scores' blocked form
# The largest |cumulative log decay| inside a chunk for which decayed_scores factors exp(G_t - G_j)
# into exp(G_t) * exp(-G_j): e^-80 ~ 1.8e-35 is still a normal float32 and K * e^80 (< 1e37 for
# K <= 128) still finite, so neither factor nor a sum of K products loses or overflows.
FACTORED_RANGE = 80.0


def _check_args(q, k, v, log_decay, erase, write, state, lead: tuple[str, ...]) -> None:
    """Shapes ``[*lead, H, K]`` etc.; ``lead`` is ``("B", "T")`` (chunked) or ``("B",)`` (step)."""
    n = len(lead)
    check_shape("q", q, (None,) * (n + 2), (*lead, "H", "K"))
    *dims, H, K = q.shape
    check_shape("k", k, (*dims, H, K), (*lead, "H", "K"))
    check_shape("v", v, (*dims, H, None), (*lead, "H", "V"))
    V = v.shape[-1]
    check_shape("log_decay", log_decay, (*dims, H, K), (*lead, "H", "K"))
    check_shape("erase", erase, (*dims, H, K), (*lead, "H", "K"))
    check_shape("write", write, (*dims, H, V), (*lead, "H", "V"))
    if state is not None or n == 1:  # the step needs a state, the chunked form may start at 0
        check_shape("state", state, (dims[0], H, K, V), ("B", "H", "K", "V"))


def decayed_scores(
    xs: tuple[torch.Tensor, ...],
    k: torch.Tensor,
    G: torch.Tensor,
    pair: torch.Tensor,
    block: int = SUB_BLOCK,
) -> tuple[torch.Tensor, ...]:
    """For each ``x`` in ``xs``: ``out[..., t, j] = sum_c x_tc k_jc exp(G_tc - G_jc)`` where
    ``pair[..., t, j]`` (``j <= t``), else 0; ``x, k, G [..., C, K]``, ``pair`` broadcasting to
    ``[..., C, C]``.

    If ``|G| <= FACTORED_RANGE`` everywhere (``G`` is cumulative from the chunk start), the
    scores are one matmul of ``x e^G`` and ``k e^-G``. Otherwise, and where the kernel cannot
    read ``G`` to choose (under ``torch.compile`` or ``torch.func``:
    :func:`~recat_rl.ops.nonfinite.can_branch_on_data`), rows are taken in blocks of
    ``block`` steps: inside a diagonal block the decays are formed pairwise (``[block, block,
    K]``, exponents masked to ``j <= t``) and contracted with every ``x`` in one matmul; below it,
    with ``r`` the last step before the row block, ``G_t - G_j = (G_t - G_r) + (G_r - G_j)``
    with both parts ``<= 0``, one matmul of decayed rows and columns.
    """
    X = torch.stack(xs)  # [S, ..., C, K]
    if can_branch_on_data(G) and bool(G.abs().amax() <= FACTORED_RANGE):
        scores = (X * G.exp()) @ (k * torch.exp(-G)).transpose(-1, -2)
        return torch.where(pair, scores, scores.new_zeros(())).unbind(0)
    C = X.shape[-2]
    rows = []
    for i0 in range(0, C, block):
        i1 = min(i0 + block, C)
        Xi, ki, Gi = X[..., i0:i1, :], k[..., i0:i1, :], G[..., i0:i1, :]
        E = masked_exp(Gi.unsqueeze(-2) - Gi.unsqueeze(-3), pair[..., i0:i1, i0:i1, None])
        diag = ((E * ki.unsqueeze(-3)) @ Xi.movedim(0, -1)).movedim(-1, 0)  # [S, ..., t, j]
        parts = [diag, diag.new_zeros(*diag.shape[:-1], C - i1)]
        if i0:
            r = G[..., i0 - 1 : i0, :]
            left = Xi * torch.exp(Gi - r)
            right = k[..., :i0, :] * torch.exp(r - G[..., :i0, :])
            below = left @ right.transpose(-1, -2)
            parts.insert(0, torch.where(pair[..., i0:i1, :i0], below, below.new_zeros(())))
        rows.append(torch.cat(parts, dim=-1))
    return torch.cat(rows, dim=-2).unbind(0)


def gated_delta_rule2_chunked(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    log_decay: torch.Tensor,
    erase: torch.Tensor,
    write: torch.Tensor,
    *,
    state: torch.Tensor | None = None,
    reset: torch.Tensor | None = None,
    chunk_size: int | None = None,
    scale: float | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gated DeltaNet-2 over a whole sequence, chunked (see the module docstring).

    Args:
        q, k: ``[B, T, H, K]``, L2-normalized over ``K``.
        v: ``[B, T, H, V]``.
        log_decay: ``g [B, T, H, K]``, ``<= 0``.
        erase: ``b [B, T, H, K]`` in ``[0, 1]``.
        write: ``w [B, T, H, V]`` in ``[0, 1]``.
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
    _check_args(q, k, v, log_decay, erase, write, state, ("B", "T"))
    B, T, H, K = q.shape
    V = v.shape[-1]
    check_reset(reset, B, T)
    torch_chunk = chunk_size_or_default(chunk_size, T)
    fast = fast_kernel("gated_deltanet2", "chunked", backend, q)
    if fast is not None:
        return fast(
            q,
            k,
            v,
            log_decay,
            erase,
            write,
            state=state,
            reset=reset,
            chunk_size=chunk_size,
            scale=scale,
        )
    dtype = q.dtype
    inputs = (q, k, v, log_decay, erase, write)
    ct = compute_dtype(*inputs, *(() if state is None else (state,)))
    scale = K**-0.5 if scale is None else scale
    fin = FiniteInputs(inputs, None if state is None else (state,), reset)
    S = q.new_zeros(B, H, K, V, dtype=ct) if state is None else fin.states[0].to(ct)
    q, k, v, g, b, w = (to_chunks(x, torch_chunk, ct) for x in fin.inputs)
    m = EpisodeMasks(reset, B, T, torch_chunk, q.device)

    G = g.cumsum(-2)  # [B, H, N, C, K]
    A, P = decayed_scores((b * k, q), k, G, m.pair)
    A = A.tril(-1)
    decay_in = masked_exp(G, m.from_start.unsqueeze(-1))
    U0, W = solve_unit_lower(A, torch.cat([w * v, decay_in * b * k], -1)).split([V, K], dim=-1)

    QW = decay_in * q - P @ W
    Kd = masked_exp(G[..., -1:, :] - G, m.to_end.unsqueeze(-1)) * k
    through = masked_exp(G[..., -1, :], m.through.unsqueeze(-1))  # [B, H, N, K]
    M = torch.diag_embed(through) - Kd.transpose(-1, -2) @ W
    o, S = pass_states(S, QW, P @ U0, M, Kd.transpose(-1, -2) @ U0, scale)
    o, S = fin.finish(from_chunks(o, T, ct), S)
    return o.to(dtype), S


def gated_delta_rule2_step(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    log_decay: torch.Tensor,
    erase: torch.Tensor,
    write: torch.Tensor,
    state: torch.Tensor,
    *,
    scale: float | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One step of Gated DeltaNet-2: ``q, k, log_decay, erase [B, H, K]``, ``v, write [B, H, V]``,
    ``state [B, H, K, V]`` -> ``(o [B, H, V], new state)``.

    ``S~ = Diag(e^g) S``, ``u = w*v - S~^T (b*k)``, ``S' = S~ + k u^T``, ``o = scale S'^T q``;
    ``q``, ``k`` L2-normalized.
    """
    _check_args(q, k, v, log_decay, erase, write, state, ("B",))
    fast = fast_kernel("gated_deltanet2", "step", backend, q)
    if fast is not None:
        return fast(q, k, v, log_decay, erase, write, state, scale=scale)
    dtype, ct = q.dtype, compute_dtype(q, k, v, log_decay, erase, write, state)
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    q, k, v, g, b, w = (x.to(ct) for x in (q, k, v, log_decay, erase, write))
    S = g.exp().unsqueeze(-1) * state.to(ct)
    u = w * v - torch.linalg.vecdot(S, (b * k).unsqueeze(-1), dim=-2)  # S~^T (b*k)
    S = torch.addcmul(S, k.unsqueeze(-1), u.unsqueeze(-2))
    o = scale * torch.linalg.vecdot(S, q.unsqueeze(-1), dim=-2)
    return o.to(dtype), S
