"""Attention blocks: causal attention over time with a bounded KV cache (a memory mixer), and
bidirectional attention over the tokens of one frame (the frame encoder's attention layer).

``CausalAttention``: ``q, k, v = W_qkv x_t`` split into ``H`` heads of ``Dh``; rotary positions
by step in the episode; ``o_t = softmax(q_t K^T / sqrt(Dh)) V`` over the last ``max_context``
steps of the episode (sliding window, see :mod:`recat_rl.ops.causal_attention`);
``y_t = W_out o_t``. State: ``"k"``, ``"v"`` ``[B, L, H, Dh]``, ``"length"``, ``"pos"`` int64 ``[B]``.

Examples:
    >>> import torch
    >>> attn = CausalAttention(16, num_heads=2, max_context=8)
    >>> x = torch.randn(3, 10, 16)
    >>> y, state = attn(x)
    >>> y.shape, state["k"].shape, state["length"].tolist()
    (torch.Size([3, 10, 16]), torch.Size([3, 8, 2, 8]), [8, 8, 8])
    >>> y_t, state = attn.step(x[:, 0], state)
    >>> y_t.shape, state["pos"].tolist()
    (torch.Size([3, 16]), [11, 11, 11])
    >>> BidirectionalAttention(16, num_heads=2)(torch.randn(3, 5, 16)).shape
    torch.Size([3, 5, 16])
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from recat_rl.nn.mixers.base import Mixer, StateShapes
from recat_rl.ops._checks import check_shape
from recat_rl.ops.causal_attention import KVCache, causal_attention_chunked, causal_attention_step


class CausalAttention(Mixer):
    """Multi-head causal self-attention over time with a bounded KV cache (the ``attention`` rule).

    Parameters: ``4 * d_model * num_heads * head_dim`` (no biases), linear in ``head_dim``.
    """

    rule = "attention"
    width_option = "head_dim"
    example_options: ClassVar[dict[int, dict[str, Any]]] = {
        32: dict(num_heads=2, max_context=128),
        64: dict(num_heads=4, max_context=1024),
        256: dict(num_heads=8, max_context=4096),
    }

    def __init__(
        self,
        d_model: int,
        *,
        num_heads: int = 8,
        head_dim: int | None = None,
        max_context: int = 2048,
        rope: bool = True,
        rope_base: float = 10000.0,
    ) -> None:
        super().__init__(d_model)
        if num_heads < 1:
            raise ValueError(f"num_heads: expected a positive int, got {num_heads}")
        if head_dim is None:
            if d_model % num_heads:
                raise ValueError(
                    f"head_dim: d_model={d_model} is not divisible by num_heads={num_heads}; "
                    "pass head_dim"
                )
            head_dim = d_model // num_heads
        if head_dim < 1 or (rope and head_dim % 2):
            raise ValueError(f"head_dim: expected a positive (even with rope) int, got {head_dim}")
        if max_context < 1:
            raise ValueError(f"max_context: expected a positive int, got {max_context}")
        self.num_heads, self.head_dim, self.max_context = num_heads, head_dim, max_context
        self.rope_base = rope_base if rope else None
        inner = num_heads * head_dim
        self.qkv = nn.Linear(d_model, 3 * inner, bias=False)
        self.out_proj = nn.Linear(inner, d_model, bias=False)

    def state_shapes(self) -> StateShapes:
        kv = (self.max_context, self.num_heads, self.head_dim)
        return {
            "k": (kv, None),
            "v": (kv, None),
            "length": ((), torch.long),
            "pos": ((), torch.long),
        }

    def _qkv(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.qkv(x).unflatten(-1, (3, self.num_heads, self.head_dim)).unbind(-3)

    @staticmethod
    def _cache(state: TensorDict) -> KVCache:
        return KVCache(state["k"], state["v"], state["length"], state["pos"])

    @staticmethod
    def _state(cache: KVCache) -> TensorDict:
        return TensorDict(cache._asdict(), batch_size=cache.length.shape, device=cache.k.device)

    def _forward(
        self, x: torch.Tensor, state: TensorDict, reset: torch.Tensor | None
    ) -> tuple[torch.Tensor, TensorDict]:
        q, k, v = self._qkv(x)
        o, cache = causal_attention_chunked(
            q, k, v, self._cache(state), reset=reset, rope_base=self.rope_base
        )
        return self.out_proj(o.flatten(-2)), self._state(cache)

    def _step(self, x: torch.Tensor, state: TensorDict) -> tuple[torch.Tensor, TensorDict]:
        q, k, v = self._qkv(x)
        o, cache = causal_attention_step(q, k, v, self._cache(state), rope_base=self.rope_base)
        return self.out_proj(o.flatten(-2)), self._state(cache)

    def extra_repr(self) -> str:
        return (
            f"{super().extra_repr()}, num_heads={self.num_heads}, head_dim={self.head_dim}, "
            f"max_context={self.max_context}, rope_base={self.rope_base}"
        )


class BidirectionalAttention(nn.Module):
    """Full multi-head self-attention over the tokens of one frame (no state, no mask in time).

    ``forward(x [B, N, D], key_padding_mask [B, N] bool, True = padding) -> [B, N, D]``: every
    token attends to every non-padding token; outputs at padding positions are computed the same
    way and are meant to be ignored. Positions are not encoded here.
    """

    def __init__(self, d_model: int, *, num_heads: int = 8) -> None:
        super().__init__()
        if num_heads < 1 or d_model % num_heads:
            raise ValueError(
                f"num_heads: expected a positive divisor of d_model={d_model}, got {num_heads}"
            )
        self.d_model, self.num_heads = d_model, num_heads
        self.qkv = nn.Linear(d_model, 3 * d_model, bias=False)
        self.out_proj = nn.Linear(d_model, d_model, bias=False)

    def forward(
        self, x: torch.Tensor, key_padding_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        check_shape("x", x, (None, None, self.d_model), ("B", "N", "D"))
        B, N, _ = x.shape
        mask = None
        if key_padding_mask is not None:
            check_shape("key_padding_mask", key_padding_mask, (B, N), ("B", "N"))
            if key_padding_mask.dtype != torch.bool:
                raise ValueError(
                    f"key_padding_mask: expected dtype torch.bool, got {key_padding_mask.dtype}"
                )
            if key_padding_mask.all(dim=1).any():
                raise ValueError("key_padding_mask: every row needs at least one non-padding token")
            mask = ~key_padding_mask[:, None, None, :]
        q, k, v = (
            t.transpose(1, 2) for t in self.qkv(x).unflatten(-1, (3, self.num_heads, -1)).unbind(2)
        )
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out_proj(o.transpose(1, 2).flatten(-2))

    def extra_repr(self) -> str:
        return f"d_model={self.d_model}, num_heads={self.num_heads}"
