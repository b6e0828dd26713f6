"""Causal softmax attention over a bounded KV cache, as a chunked form and a single step.

Cache (:class:`KVCache`): ``k``, ``v`` ``[B, L, H, Dh]`` with ``L = max_context``, ``length``
int64 ``[B]`` (valid entries, ``0 <= length <= L``) and ``pos`` int64 ``[B]`` (steps seen since
the episode start; the position used by the rotary embedding). Packing: a ring buffer, the
step at episode position ``p`` is stored at slot ``p mod L``: slot ``i`` holds position
``pos - 1 - age_i`` with ``age_i = (pos - 1 - i) mod L`` and is valid iff ``age_i < length``. A
step writes one slot and moves nothing. Keys are stored already rotated.

Full-cache rule (sliding window): when the cache is full the oldest entry is dropped, so step
``t`` attends to the last ``L`` steps of its episode, itself included,

    o_t = sum_{s in W_t} softmax_s(scale * q_t . k_s) v_s,   W_t = {s : t - L < s <= t, same episode}

Attention over the whole episode is the special case ``L >=`` episode length.

Non-finite inputs stay causal: a NaN or inf in ``q, k, v`` at step ``t`` reaches only the
queries that attend to ``t`` (steps after ``t`` in its episode and window), never earlier steps
nor steps after the next reset (masking with ``where``, not multiplication by zero).

Resets: ``reset[b, t] = True`` starts a new episode at ``t``: from ``t`` on the cache and the
steps before ``t`` are invisible (a block-causal mask) and the position restarts at 0. The step
form takes no reset: the caller zeroes the cache of a row that starts a new episode
(:func:`empty_cache`), which is what the chunked form does at a reset.

Rotary embedding (``rope_base`` given): ``q`` and ``k`` of step ``t`` are rotated by the angle
``p_t * base^(-2i/Dh)`` on channel pairs ``(i, i + Dh/2)``, ``p_t`` the position in the episode,
before ``k`` is written into the cache; scores then depend only on ``p_t - p_s``.

Examples:
    >>> import torch
    >>> B, T, H, Dh, L = 2, 5, 2, 4, 3
    >>> q, k, v = (torch.randn(B, T, H, Dh) for _ in range(3))
    >>> o, cache = causal_attention_chunked(q, k, v, empty_cache(B, L, H, Dh), rope_base=1e4)
    >>> o.shape, cache.length.tolist(), cache.pos.tolist()
    (torch.Size([2, 5, 2, 4]), [3, 3], [5, 5])
    >>> c, outs = empty_cache(B, L, H, Dh), []
    >>> for t in range(T):
    ...     o_t, c = causal_attention_step(q[:, t], k[:, t], v[:, t], c, rope_base=1e4)
    ...     outs.append(o_t)
    >>> torch.allclose(torch.stack(outs, 1), o, atol=1e-5), torch.allclose(c.k, cache.k)
    (True, True)
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from recat_rl.ops._checks import check_reset, check_shape


class KVCache(NamedTuple):
    """Bounded KV cache; see the module docstring for the packing and the full-cache rule."""

    k: torch.Tensor  # [B, L, H, Dh]
    v: torch.Tensor  # [B, L, H, Dh]
    length: torch.Tensor  # [B] int64, valid entries
    pos: torch.Tensor  # [B] int64, steps since the episode start


def empty_cache(
    batch_size: int,
    max_context: int,
    num_heads: int,
    head_dim: int,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> KVCache:
    """The cache of a fresh episode: zero buffers ``[B, L, H, Dh]``, ``length = pos = 0``."""
    if max_context < 1:
        raise ValueError(f"max_context: expected >= 1, got {max_context}")
    shape = (batch_size, max_context, num_heads, head_dim)
    zeros = torch.zeros(batch_size, dtype=torch.long, device=device)
    return KVCache(
        torch.zeros(shape, dtype=dtype, device=device),
        torch.zeros(shape, dtype=dtype, device=device),
        zeros,
        zeros.clone(),
    )


def rotary(x: torch.Tensor, pos: torch.Tensor, base: float) -> torch.Tensor:
    """Rotate ``x [..., H, Dh]`` by position ``pos [...]`` (int): pairs ``(i, i + Dh/2)`` turn
    by ``pos * base^(-2i/Dh)``. Norms are kept and ``rotary(q, p) . rotary(k, s)`` depends on
    ``p - s`` only.

    Examples:
        >>> x = torch.randn(3, 2, 4)
        >>> torch.allclose(rotary(x, torch.zeros(3, dtype=torch.long), 1e4), x)
        True
    """
    return _rotate(x, *_rotation(pos, x.shape[-1], base, x.dtype))


def _rotation(
    pos: torch.Tensor, dim: int, base: float, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """``cos, sin [..., 1, Dh/2]`` of the rotary angles (computed in float64)."""
    half = dim // 2
    inv_freq = base ** (-torch.arange(half, dtype=torch.float64, device=pos.device) / half)
    angle = (pos.to(torch.float64).unsqueeze(-1) * inv_freq).unsqueeze(-2)
    return angle.cos().to(dtype), angle.sin().to(dtype)


def _rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


def _check(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    cache: KVCache,
    names: tuple[str, ...],
    rope_base: float | None,
) -> None:
    check_shape("q", q, (None,) * len(names), names)
    for name, t in (("k", k), ("v", v)):
        check_shape(name, t, tuple(q.shape), names)
    if not (q.is_floating_point() and q.dtype == k.dtype == v.dtype):
        raise ValueError(
            f"q, k, v: expected one floating dtype, got {q.dtype}, {k.dtype}, {v.dtype}"
        )
    if rope_base is not None and q.shape[-1] % 2:
        raise ValueError(f"q: the rotary embedding needs an even head dim Dh, got {q.shape[-1]}")
    if not isinstance(cache, KVCache):
        raise ValueError(f"cache: expected a KVCache (see empty_cache), got {type(cache)}")
    B, H, Dh = q.shape[0], q.shape[-2], q.shape[-1]
    cache_names = ("B", "L", "H", "Dh")
    check_shape("cache.k", cache.k, (B, None, H, Dh), cache_names)
    L = cache.k.shape[1]
    if L < 1:
        raise ValueError(f"cache.k: expected max_context L >= 1, got shape {tuple(cache.k.shape)}")
    check_shape("cache.v", cache.v, (B, L, H, Dh), cache_names)
    if not (cache.k.is_floating_point() and cache.k.dtype == cache.v.dtype):
        raise ValueError(
            f"cache.k, cache.v: expected one floating dtype, got {cache.k.dtype}, {cache.v.dtype}"
        )
    for name, t in (("cache.length", cache.length), ("cache.pos", cache.pos)):
        check_shape(name, t, (B,), ("B",))
        if t.dtype != torch.long:
            raise ValueError(f"{name}: expected dtype torch.int64, got {t.dtype}")


def causal_attention_chunked(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    cache: KVCache,
    *,
    reset: torch.Tensor | None = None,
    scale: float | None = None,
    rope_base: float | None = None,
    block_size: int = 256,
) -> tuple[torch.Tensor, KVCache]:
    """Attend ``q, k, v [B, T, H, Dh]`` causally over the cache and the sequence.

    Equals a loop of :func:`causal_attention_step` (zeroing the cache at each reset), also once
    the cache is full and for ``T > L``: each query sees the cache entries and sequence steps of
    its own episode among its last ``L`` steps. Queries run in blocks of ``block_size``, each over
    the keys it can reach, so memory is ``O(block_size * (L + block_size))``, not ``O(T^2)``.
    Returns ``o [B, T, H, Dh]`` and the cache after the sequence: the last
    ``min(L, steps in the current episode)`` entries, packed as the step form packs them. An
    empty cache (``length == 0`` in every row) is skipped, at the cost of one host sync.
    ``scale`` defaults to ``Dh ** -0.5``; see the module docstring for ``reset`` and ``rope_base``.
    """
    _check(q, k, v, cache, ("B", "T", "H", "Dh"), rope_base)
    B, T, _, Dh = q.shape
    check_reset(reset, B, T)
    if block_size < 1:
        raise ValueError(f"block_size: expected >= 1, got {block_size}")
    L, dev = cache.k.shape[1], q.device
    t_idx = torch.arange(T, device=dev)
    if reset is None:
        start = torch.full((B, T), -1, dtype=torch.long, device=dev)
    else:  # index of the last reset at or before t (-1: none), i.e. the episode of step t
        start = torch.where(reset, t_idx, -1).cummax(dim=1).values
    fresh = start < 0  # step t is still in the cache's episode
    pos = torch.where(fresh, cache.pos.unsqueeze(1) + t_idx, t_idx - start)
    if rope_base is not None:
        cos, sin = _rotation(pos, Dh, rope_base, q.dtype)
        q, k = _rotate(q, cos, sin), _rotate(k, cos, sin)

    length = cache.length.unsqueeze(1)  # [B, 1]
    age = _age(cache.pos, L)  # [B, L]: slot i was written age + 1 steps before step 0
    ck, cv = cache.k.to(q.dtype), cache.v.to(q.dtype)
    cache_used = bool(cache.length.any())  # skip an empty cache (a sequence from episode start)
    # one sync: non-finite keys/values need the masked path (see _masked_attention), and so
    # do torch.func transforms (vmap), under which the check cannot be read on the host
    tensors = (k, v, ck, cv) if cache_used else (k, v)
    finite = not any(map(torch._C._functorch.is_functorch_wrapped_tensor, tensors)) and bool(
        torch.stack([torch.isfinite(t).all() for t in tensors]).all()
    )
    outs = []
    for t0 in range(0, T, block_size):
        t1 = min(T, t0 + block_size)
        s0 = max(0, t0 - L + 1)  # earliest sequence step any query of the block can see
        tq, ts = t_idx[t0:t1], t_idx[s0:t1]
        seq_mask = (
            (ts <= tq[:, None])
            & (tq[:, None] - ts < L)
            & (start[:, s0:t1].unsqueeze(1) == start[:, t0:t1].unsqueeze(2))
        )  # [B, Q, S]
        keys, values = k[:, s0:t1], v[:, s0:t1]
        if cache_used and t0 + 1 < L:  # a cache entry is visible only from t <= L - 2
            cache_mask = (
                fresh[:, t0:t1, None]
                & (age < length).unsqueeze(1)
                & (tq[:, None] + age.unsqueeze(1) + 1 < L)
            )  # [B, Q, L]
            seq_mask = torch.cat([cache_mask, seq_mask], dim=2)
            keys, values = torch.cat([ck, keys], dim=1), torch.cat([cv, values], dim=1)
        attend = F.scaled_dot_product_attention if finite else _masked_attention
        o = attend(
            q[:, t0:t1].transpose(1, 2),
            keys.transpose(1, 2),
            values.transpose(1, 2),
            attn_mask=seq_mask.unsqueeze(1),
            scale=scale,
        )
        outs.append(o.transpose(1, 2))
    return torch.cat(outs, dim=1), _pack_chunk(cache, k, v, start[:, -1])


def _masked_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    *,
    attn_mask: torch.Tensor,
    scale: float | None,
) -> torch.Tensor:
    """``scaled_dot_product_attention`` for keys/values with non-finite entries, causal under
    NaN: SDPA adds the mask to the scores and multiplies masked values by a zero weight, so one
    NaN key or value spoils every query. Here non-finite keys/values are replaced by zeros with
    ``where`` before attending, and a query whose mask shows one gets NaN (what attending to it
    gives); queries that cannot see it are untouched. ``q, k, v [B, H, S, Dh]``, mask
    ``[B, 1, Q, S]``.
    """
    bad = ~(torch.isfinite(k).all(-1) & torch.isfinite(v).all(-1))  # [B, H, S]
    k, v = (torch.where(bad.unsqueeze(-1), 0.0, t) for t in (k, v))
    o = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, scale=scale)
    sees_bad = (attn_mask & bad.unsqueeze(-2)).any(-1, keepdim=True)  # [B, H, Q, 1]
    return torch.where(sees_bad, float("nan"), o)


def _age(pos: torch.Tensor, L: int) -> torch.Tensor:
    """``age [B, L] = (pos - 1 - i) mod L``: slot ``i`` holds episode position ``pos - 1 - age``."""
    return (pos.unsqueeze(1) - 1 - torch.arange(L, device=pos.device)).remainder(L)


def _pack_chunk(cache: KVCache, k: torch.Tensor, v: torch.Tensor, last: torch.Tensor) -> KVCache:
    """The cache after ``k, v [B, T, ...]``; ``last [B]``: the row's last reset index or -1.

    Slot ``i`` takes the sequence step ``T - 1 - age_i`` if that step is in the current episode
    and among the last ``L``; else it keeps its old entry (zero after a reset).
    """
    T, L = k.shape[1], cache.k.shape[1]
    restarted = last >= 0
    pos = torch.where(restarted, T - last, cache.pos + T)
    length = torch.where(restarted, pos, cache.length + T).clamp(max=L)
    age = _age(pos, L)
    from_seq = age < torch.minimum(T - last.clamp(min=0), length).unsqueeze(1)  # [B, L]
    index = (T - 1 - age).clamp(min=0)[..., None, None].expand(-1, -1, *k.shape[2:])
    keep = ~restarted[:, None, None, None]
    from_seq = from_seq[..., None, None]

    def pack(buf: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
        old = torch.where(keep, buf, 0.0)
        return torch.where(from_seq, new.to(buf.dtype).gather(1, index), old)

    return KVCache(pack(cache.k, k), pack(cache.v, v), length, pos)


def causal_attention_step(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    cache: KVCache,
    *,
    scale: float | None = None,
    rope_base: float | None = None,
) -> tuple[torch.Tensor, KVCache]:
    """One step ``q, k, v [B, H, Dh]``: rotate by ``cache.pos`` (if ``rope_base``), write
    ``k, v`` at slot ``pos mod L`` (over the oldest entry when the cache is full), attend over
    the valid entries.

    The input cache is not modified: the new one is a copy (``O(L)`` per step). Returns
    ``(o [B, H, Dh], new cache)``.
    """
    _check(q, k, v, cache, ("B", "H", "Dh"), rope_base)
    Dh, L = q.shape[-1], cache.k.shape[1]
    if rope_base is not None:
        cos, sin = _rotation(cache.pos, Dh, rope_base, q.dtype)
        q, k = _rotate(q, cos, sin), _rotate(k, cos, sin)
    slot = (torch.arange(q.shape[0], device=q.device), cache.pos.remainder(L))
    new_k = cache.k.index_put(slot, k.to(cache.k.dtype))  # a copy with one slot per row written
    new_v = cache.v.index_put(slot, v.to(cache.v.dtype))
    pos, length = cache.pos + 1, (cache.length + 1).clamp(max=L)
    valid = _age(pos, L) < length.unsqueeze(1)  # [B, L]
    keys, values = new_k, new_v
    if q.device.type == "cpu" and not torch.compiler.is_compiling():
        # a row's valid slots lie below min(pos, L) unless it holds more entries than steps:
        # attend over that prefix only (one host read; cost then grows with the episode). A
        # compiled step (no host read in a graph) attends over all L slots, masked alike.
        n = min(L, int(torch.where(length > pos, L, pos).max()))
        keys, values, valid = new_k[:, :n], new_v[:, :n], valid[:, :n]
    o = F.scaled_dot_product_attention(
        q.unsqueeze(2),  # [B, H, 1, Dh]
        keys.to(q.dtype).transpose(1, 2),
        values.to(q.dtype).transpose(1, 2),
        attn_mask=valid[:, None, None, :],
        scale=scale,
    )
    return o.squeeze(2), KVCache(new_k, new_v, length, pos)
