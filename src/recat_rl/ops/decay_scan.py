"""Chunked scan of a linear recurrence with one scalar decay per head and step.

The shared core of Mamba-2 (SSD) and Mamba-3. Per batch row and head, with state
``h in R^{P x N}``::

    h_t = a_t * h_{t-1} + v_t k_t^T,      a_t = exp(log_a_t) in (0, 1]
    y_t = h_t q_t

A ``reset`` at ``t`` zeroes the state before step ``t`` is written (a new episode starts at t).
``q`` and ``k`` come per head or per group of heads (``[.., G, N]`` with ``G`` dividing ``H``;
heads ``g R .. g R + R - 1``, ``R = H / G``, read group ``g``): Mamba-2 shares ``B`` and ``C``
across the heads of a group, and the chunked form then forms a group's ``q k^T`` once.

The chunked form splits time into chunks of ``L`` steps (SSD, Dao & Gu 2024):

* intra-chunk: ``y_i += sum_{j <= i} exp(G_i - G_j) (q_i . k_j) v_j`` with ``G`` the cumulative
  log decay inside the chunk -- a masked, decayed attention;
* chunk states: ``S_c = sum_j exp(G_last - G_j) v_j k_j^T``;
* inter-chunk: ``h_c = exp(G_last) h_{c-1} + S_c`` (a short sequential loop over chunks) and
  ``y_i += exp(G_i) h_{c-1} q_i``.

Resets never enter the exponents: a pair ``(i, j)`` only interacts when both lie in the same
episode (``segment_ids``), so masked entries are exactly zero (``where``, never a product with a
0/1 mask) and gradients stay finite. Non-finite inputs are handled as in
:mod:`recat_rl.ops.nonfinite`: a bad step spoils only its own episode from that step on.
The state is float32 (float64 for float64 input), the output in the dtype of ``v``
(:mod:`recat_rl.ops.precision`).

Examples:
    >>> import torch
    >>> B, T, H, N, P = 2, 10, 3, 4, 5
    >>> q, k = torch.randn(B, T, H, N), torch.randn(B, T, H, N)
    >>> v, log_a = torch.randn(B, T, H, P), -torch.rand(B, T, H)
    >>> y, h = decay_scan_chunked(q, k, v, log_a, chunk_size=4)
    >>> h0 = torch.zeros(B, H, P, N); ys = []
    >>> for t in range(T):
    ...     yt, h0 = decay_scan_step(q[:, t], k[:, t], v[:, t], log_a[:, t], h0)
    ...     ys.append(yt)
    >>> torch.allclose(torch.stack(ys, 1), y, atol=1e-5), torch.allclose(h0, h, atol=1e-5)
    (True, True)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from recat_rl.ops._checks import check_reset, check_shape, chunk_size_or_default, segment_ids
from recat_rl.ops.nonfinite import FiniteInputs
from recat_rl.ops.precision import compute_dtype


def _check(q, k, v, log_a, state, time_axis: bool) -> tuple[int, ...]:
    """Shapes; ``q``/``k`` may come per head (``G = H``) or per group of heads (``G`` dividing
    ``H``, heads ``g R .. g R + R - 1`` reading group ``g``, as Mamba-2's ``n_groups``)."""
    lead = ("B", "T") if time_axis else ("B",)
    check_shape("v", v, (None,) * (len(lead) + 2), (*lead, "H", "P"))
    dims = tuple(v.shape[: len(lead) + 1])
    H, P = v.shape[-2], v.shape[-1]
    check_shape("q", q, (*dims[:-1], None, None), (*lead, "G", "N"))
    G, N = q.shape[-2], q.shape[-1]
    if H % G:
        raise ValueError(
            f"q: expected a number of groups G dividing the heads H={H} of v, got G={G}"
        )
    check_shape("k", k, tuple(q.shape), (*lead, "G", "N"))
    check_shape("log_a", log_a, dims, (*lead, "H"))
    if state is not None:
        check_shape("state", state, (dims[0], H, P, N), ("B", "H", "P", "N"))
    return dims


def heads_of_groups(t: torch.Tensor, heads: int) -> torch.Tensor:
    """``[.., G, N] -> [.., H, N]``: each group's entry repeated for its ``H / G`` heads (for a
    kernel that takes ``q``/``k`` per head only).

    Examples:
        >>> heads_of_groups(torch.tensor([[1.0], [2.0]]), 4).flatten().tolist()
        [1.0, 1.0, 2.0, 2.0]
    """
    groups = t.shape[-2]
    return t if groups == heads else t.repeat_interleave(heads // groups, dim=-2)


def decay_scan_step(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, log_a: torch.Tensor, state: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """One step: ``q, k [B,G,N]`` (``G`` dividing ``H``), ``v [B,H,P]``, ``log_a [B,H]``,
    ``state [B,H,P,N]``.

    Returns ``y [B,H,P]`` in the dtype of ``v`` and the new state in float32 (float64 if an input
    or the state is float64).
    """
    Bsz, H = _check(q, k, v, log_a, state, time_axis=False)
    dt = compute_dtype(q, k, v, log_a, state)
    G, N, P = q.shape[1], q.shape[-1], v.shape[-1]
    q, k, v_, log_a = (t.to(dt) for t in (q, k, v, log_a))
    q, k = q.view(Bsz, G, 1, 1, N), k.view(Bsz, G, 1, 1, N)  # a group's heads share them
    decay = log_a.exp().view(Bsz, G, H // G, 1, 1)
    h = state.to(dt).view(Bsz, G, H // G, P, N) * decay + v_.view(Bsz, G, -1, P, 1) * k
    y = torch.linalg.vecdot(h, q)  # h q (einsum is ~5x slower at this size)
    h, y = h.view(Bsz, H, P, N), y.view(Bsz, H, P)
    return y.to(v.dtype), h


def decay_scan_chunked(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    log_a: torch.Tensor,
    *,
    state: torch.Tensor | None = None,
    reset: torch.Tensor | None = None,
    chunk_size: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Whole sequence: ``q, k [B,T,G,N]`` (``G`` dividing ``H``: per head or per group of
    heads), ``v [B,T,H,P]``, ``log_a [B,T,H]``, ``reset [B,T]``;
    ``chunk_size`` steps per chunk (``None``: :data:`~recat_rl.ops._checks.TORCH_CHUNK_SIZE`).

    Returns ``y [B,T,H,P]`` (dtype of ``v``) and the final state ``[B,H,P,N]`` (float32 or
    float64). Non-finite inputs spoil only their own episode from their step on.
    """
    Bsz, T, _ = _check(q, k, v, log_a, state, time_axis=True)
    check_reset(reset, Bsz, T)
    chunk_size = chunk_size_or_default(chunk_size, T)
    fin = FiniteInputs((q, k, v, log_a), None if state is None else (state,), reset)
    state = None if state is None else fin.states[0]
    y, h = decay_scan_finite(*fin.inputs, state=state, reset=reset, chunk_size=chunk_size)
    y, h = fin.finish(y, h)
    return y.to(v.dtype), h


def decay_scan_finite(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    log_a: torch.Tensor,
    *,
    state: torch.Tensor | None,
    reset: torch.Tensor | None,
    chunk_size: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`decay_scan_chunked` on checked, finite inputs; ``y`` and the state in the compute
    dtype (float32 or float64).

    Works head-major (``[B, G, R, c, L, ...]``: ``G`` groups of ``q``/``k``, ``R = H / G`` heads
    per group, ``c`` chunks of ``L`` steps), so every product is one batched matmul over
    contiguous chunks, and a group's ``q k^T`` is formed once for all of its heads."""
    Bsz, T, Gq = q.shape[:3]
    H, N, P = v.shape[2], q.shape[-1], v.shape[-1]
    R = H // Gq
    dt = compute_dtype(q, k, v, log_a, *(() if state is None else (state,)))
    h = q.new_zeros(Bsz, H, P, N, dtype=dt) if state is None else state.to(dt)
    seg = segment_ids(reset, Bsz, T, q.device)
    L = min(chunk_size, T)
    pad = (-T) % L
    q, k, v, log_a = (t.to(dt) for t in (q, k, v, log_a))
    if pad:  # padded steps: no decay, no write, same episode as the last step
        q, k, v = (F.pad(t, (0, 0, 0, 0, 0, pad)) for t in (q, k, v))
        log_a = F.pad(log_a, (0, 0, 0, pad))
        seg = torch.cat([seg, seg[:, -1:].expand(Bsz, pad)], dim=1)
    nc = (T + pad) // L
    q, k = (t.reshape(Bsz, nc, L, Gq, 1, N).permute(0, 3, 4, 1, 2, 5) for t in (q, k))
    v = v.reshape(Bsz, nc, L, Gq, R, P).permute(0, 3, 4, 1, 2, 5)  # [B,G,R,c,L,P]
    G = log_a.reshape(Bsz, nc, L, Gq, R).permute(0, 3, 4, 1, 2).cumsum(-1)  # [B,G,R,c,L]
    seg = seg.reshape(Bsz, 1, 1, nc, L)
    # intra-chunk: decayed, causal, same-episode attention
    causal = torch.ones(L, L, dtype=torch.bool, device=q.device).tril()
    same = (seg.unsqueeze(-1) == seg.unsqueeze(-2)) & causal  # [B,1,1,c,i,j]
    decay = (G.unsqueeze(-1) - G.unsqueeze(-2)).masked_fill(~same, float("-inf")).exp()
    y = ((q @ k.transpose(-1, -2)) * decay) @ v  # finite inputs: exact zeros off the episode
    # each chunk's own contribution to the state at its last step
    G_last = G[..., -1:]  # [B,G,R,c,1]
    to_last = seg == seg[..., -1:]  # [B,1,1,c,L]
    w_last = (G_last - G).masked_fill(~to_last, float("-inf")).exp()
    S = (v * w_last.unsqueeze(-1)).transpose(-1, -2) @ k  # [B,G,R,c,P,N]
    # pass states across chunks; seg_in: the episode of the state entering each chunk
    seg_in = torch.cat([seg.new_zeros(Bsz, 1, 1, 1), seg[..., :-1, -1]], dim=-1)  # [B,1,1,c]
    keep_in = seg == seg_in.unsqueeze(-1)  # [B,1,1,c,L]: the entering state counts
    carry = G_last.squeeze(-1).masked_fill(~keep_in[..., -1], float("-inf")).exp()  # [B,G,R,c]
    h = h.view(Bsz, Gq, R, P, N)
    h_in = []
    for c in range(nc):
        h_in.append(h)
        h = carry[..., c, None, None] * h + S[..., c, :, :]
    h_in = torch.stack(h_in, 3)  # [B,G,R,c,P,N]
    w_in = G.masked_fill(~keep_in, float("-inf")).exp()  # [B,G,R,c,L]
    y = y + (q @ h_in.transpose(-1, -2)) * w_in.unsqueeze(-1)
    y = y.permute(0, 3, 4, 1, 2, 5).reshape(Bsz, nc * L, H, P)[:, :T]
    return y, h.reshape(Bsz, H, P, N)
