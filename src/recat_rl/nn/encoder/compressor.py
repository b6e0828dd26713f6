"""Language-conditioned token compressor for one camera's patch grid (after Compressor-VLA).

For a patch grid ``P [N, G*G, C]`` and a pooled instruction ``l [N, cond_dim]``:

* global tokens: ``Z_g = Block_g(FiLM_g(Q_g; l), P)`` with learned queries ``Q_g [n_global, D]``
  cross-attending to all ``G*G`` patches (the paper's
  ``CrossAttn(gamma(l) * Q + beta(l), P)``);
* local tokens: the grid is cut into ``(G / w)^2`` non-overlapping ``w x w`` windows; window
  ``k`` has its own learned query ``Q_l[k]``, FiLM-modulated the same way, that cross-attends
  only to the ``w*w`` patches of its window;
* output ``[Z_g, Z_l]``: ``[N, n_global + (G / w)^2, D]`` (the paper: 80 tokens per camera,
  e.g. 64 global + 16 windows of 4x4 on a 16x16 grid).

``Block(q, P) = q' + MLP(norm(q'))`` with ``q' = q + CrossAttn(norm(q), norm(P))``; patches are
first mapped to width ``D`` by ``Linear(LayerNorm(P))``. The patch order is row-major
(``index = row * G + col``), as vision transformers emit it.

Examples:
    >>> import torch
    >>> comp = TokenCompressor(dim=32, grid=8, num_global=6, window=4, cond_dim=16, in_dim=24,
    ...                        num_heads=4)
    >>> comp.num_tokens
    10
    >>> comp(torch.randn(2, 64, 24), torch.randn(2, 16)).shape
    torch.Size([2, 10, 32])
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from recat_rl.nn.film import FiLM
from recat_rl.ops._checks import check_shape


class CrossAttention(nn.Module):
    """Multi-head attention of queries ``q [B, M, D]`` to a context ``kv [B, L, D]`` (no mask)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if num_heads < 1 or dim % num_heads:
            raise ValueError(
                f"num_heads: expected a positive divisor of dim={dim}, got {num_heads}"
            )
        self.num_heads = num_heads
        self.q_proj = nn.Linear(dim, dim, bias=False)
        self.kv_proj = nn.Linear(dim, 2 * dim, bias=False)
        self.out_proj = nn.Linear(dim, dim, bias=False)

    def forward(self, q: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        h = self.num_heads
        q = self.q_proj(q).unflatten(-1, (h, -1)).transpose(1, 2)
        k, v = (t.transpose(1, 2) for t in self.kv_proj(kv).unflatten(-1, (2, h, -1)).unbind(2))
        o = F.scaled_dot_product_attention(q, k, v)
        return self.out_proj(o.transpose(1, 2).flatten(-2))


class CompressorBlock(nn.Module):
    """``q' = q + CrossAttn(norm(q), norm(kv))``; ``q' + MLP(norm(q'))``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: int = 4) -> None:
        super().__init__()
        self.norm_q, self.norm_kv, self.norm_mlp = (nn.LayerNorm(dim) for _ in range(3))
        self.attn = CrossAttention(dim, num_heads)
        self.mlp = nn.Sequential(
            nn.Linear(dim, mlp_ratio * dim), nn.GELU(), nn.Linear(mlp_ratio * dim, dim)
        )

    def forward(self, q: torch.Tensor, kv: torch.Tensor) -> torch.Tensor:
        q = q + self.attn(self.norm_q(q), self.norm_kv(kv))
        return q + self.mlp(self.norm_mlp(q))


class TokenCompressor(nn.Module):
    """Patch grid ``[N, grid*grid, in_dim]`` + condition ``[N, cond_dim]`` -> tokens
    ``[N, num_global + (grid // window)**2, dim]``; see the module docstring."""

    def __init__(
        self,
        dim: int,
        grid: int,
        num_global: int,
        window: int,
        cond_dim: int,
        *,
        in_dim: int | None = None,
        num_heads: int = 8,
        mlp_ratio: int = 4,
    ) -> None:
        super().__init__()
        if window < 1 or grid % window:
            raise ValueError(f"window: expected a positive divisor of grid={grid}, got {window}")
        if num_global < 0:
            raise ValueError(f"num_global: expected a non-negative int, got {num_global}")
        self.dim, self.grid, self.window = dim, grid, window
        self.in_dim = dim if in_dim is None else in_dim
        self.num_global, self.num_windows = num_global, (grid // window) ** 2
        self.patch_proj = nn.Sequential(nn.LayerNorm(self.in_dim), nn.Linear(self.in_dim, dim))
        self.global_queries = nn.Parameter(torch.randn(num_global, dim) * dim**-0.5)
        self.local_queries = nn.Parameter(torch.randn(self.num_windows, dim) * dim**-0.5)
        self.global_film, self.local_film = FiLM(dim, cond_dim), FiLM(dim, cond_dim)
        self.global_block = CompressorBlock(dim, num_heads, mlp_ratio)
        self.local_block = CompressorBlock(dim, num_heads, mlp_ratio)

    @property
    def num_tokens(self) -> int:
        """Output tokens per image: ``num_global + (grid // window) ** 2``."""
        return self.num_global + self.num_windows

    def windows(self, patches: torch.Tensor) -> torch.Tensor:
        """``[N, G*G, D] -> [N * (G/w)^2, w*w, D]``, windows in row-major order."""
        N, g, w = patches.shape[0], self.grid, self.window
        x = patches.reshape(N, g // w, w, g // w, w, -1).transpose(2, 3)
        return x.reshape(N * self.num_windows, w * w, -1)

    def forward(self, patches: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        check_shape("patches", patches, (None, self.grid**2, self.in_dim), ("N", "G*G", "C"))
        N = patches.shape[0]
        p = self.patch_proj(patches)
        out = []
        if self.num_global:
            q = self.global_film(self.global_queries.expand(N, -1, -1), cond)
            out.append(self.global_block(q, p))
        q = self.local_film(self.local_queries.expand(N, -1, -1), cond)
        local = self.local_block(q.reshape(N * self.num_windows, 1, self.dim), self.windows(p))
        out.append(local.reshape(N, self.num_windows, self.dim))
        return torch.cat(out, dim=1)

    def extra_repr(self) -> str:
        return (
            f"grid={self.grid}, window={self.window}, num_global={self.num_global}, "
            f"num_windows={self.num_windows}"
        )
