"""Chunked scan of a linear recurrence with one scalar decay per head and step.

The shared core of Mamba-2 (SSD) and Mamba-3. Per batch row and head, with state
``h in R^{P x N}``::

    h_t = a_t * h_{t-1} + v_t k_t^T,      a_t = exp(log_a_t) in (0, 1]
    y_t = h_t q_t

A ``reset`` at ``t`` zeroes the state before step ``t`` is written (a new episode starts at t).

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
    lead = ("B", "T") if time_axis else ("B",)
    check_shape("q", q, (None,) * (len(lead) + 2), (*lead, "H", "N"))
    dims = tuple(q.shape[: len(lead) + 1])
    H, N = q.shape[-2], q.shape[-1]
    check_shape("k", k, (*dims, N), (*lead, "H", "N"))
    check_shape("v", v, (*dims, None), (*lead, "H", "P"))
    check_shape("log_a", log_a, dims, (*lead, "H"))
    if state is not None:
        check_shape("state", state, (dims[0], H, v.shape[-1], N), ("B", "H", "P", "N"))
    return dims


def decay_scan_step(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, log_a: torch.Tensor, state: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """One step: ``q, k [B,H,N]``, ``v [B,H,P]``, ``log_a [B,H]``, ``state [B,H,P,N]``.

    Returns ``y [B,H,P]`` in the dtype of ``v`` and the new state in float32 (float64 if an input
    or the state is float64).
    """
    _check(q, k, v, log_a, state, time_axis=False)
    dt = compute_dtype(q, k, v, log_a, state)
    q, k, v_, log_a = (t.to(dt) for t in (q, k, v, log_a))
    h = state.to(dt) * log_a.exp()[..., None, None] + v_.unsqueeze(-1) * k.unsqueeze(-2)
    y = torch.linalg.vecdot(h, q.unsqueeze(-2))  # h q (einsum is ~5x slower at this size)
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
    """Whole sequence: ``q, k [B,T,H,N]``, ``v [B,T,H,P]``, ``log_a [B,T,H]``, ``reset [B,T]``;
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
    dtype (float32 or float64)."""
    Bsz, T, H = q.shape[:3]
    dt = compute_dtype(q, k, v, log_a, *(() if state is None else (state,)))
    N, P = q.shape[-1], v.shape[-1]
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
    q, k, v = (t.reshape(Bsz, nc, L, H, -1) for t in (q, k, v))
    G = log_a.reshape(Bsz, nc, L, H).cumsum(2)  # [B,c,L,H]
    seg = seg.reshape(Bsz, nc, L)

    # intra-chunk: decayed, causal, same-episode attention
    causal = torch.ones(L, L, dtype=torch.bool, device=q.device).tril()
    same = ((seg.unsqueeze(-1) == seg.unsqueeze(-2)) & causal).unsqueeze(2)  # [B,c,1,i,j]
    diff = G.transpose(2, 3).unsqueeze(-1) - G.transpose(2, 3).unsqueeze(-2)  # [B,c,H,i,j]
    decay = diff.masked_fill(~same, float("-inf")).exp()
    scores = torch.einsum("bcihn,bcjhn->bchij", q, k) * decay  # finite inputs: exact zeros
    y = torch.einsum("bchij,bcjhp->bcihp", scores, v)

    # each chunk's own contribution to the state at its last step
    G_last = G[:, :, -1:]  # [B,c,1,H]
    to_last = (seg == seg[:, :, -1:]).unsqueeze(-1)  # [B,c,L,1]
    w_last = (G_last - G).masked_fill(~to_last, float("-inf")).exp()
    S = torch.einsum("bcjh,bcjhp,bcjhn->bchpn", w_last, v, k)

    # pass states across chunks; seg_in: the episode of the state entering each chunk
    seg_in = torch.cat([seg.new_zeros(Bsz, 1), seg[:, :-1, -1]], dim=1)  # [B,c]
    keep_in = (seg == seg_in.unsqueeze(-1)).unsqueeze(-1)  # [B,c,L,1] the entering state counts
    carry = G_last.squeeze(2).masked_fill(~keep_in[:, :, -1], float("-inf")).exp()  # [B,c,H]
    h_in = []
    for c in range(nc):
        h_in.append(h)
        h = carry[:, c, :, None, None] * h + S[:, c]
    h_in = torch.stack(h_in, 1)  # [B,c,H,P,N]
    w_in = G.masked_fill(~keep_in, float("-inf")).exp()  # [B,c,L,H]
    y = y + torch.einsum("bcihn,bchpn->bcihp", q, h_in) * w_in.unsqueeze(-1)

    return y.reshape(Bsz, nc * L, H, P)[:, :T], h
