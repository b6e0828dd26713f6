"""Normalization layers of the mixers.

``GatedRMSNorm``: ``y = RMSNorm(x * silu(z)) * weight`` (Mamba-2's gated norm, gate before norm).

Examples:
    >>> import torch
    >>> norm = GatedRMSNorm(8)
    >>> norm(torch.randn(2, 8), torch.randn(2, 8)).shape
    torch.Size([2, 8])
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class GatedRMSNorm(nn.Module):
    """RMS norm of ``x * silu(z)`` over the last dim, optionally per group of channels."""

    def __init__(self, dim: int, eps: float = 1e-6, group_size: int | None = None) -> None:
        super().__init__()
        self.eps = eps
        self.group_size = group_size or dim
        if dim % self.group_size:
            raise ValueError(f"group_size: expected a divisor of dim={dim}, got {group_size}")
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        if z is not None:
            x = x * F.silu(z)
        shape = x.shape
        g = x.reshape(*shape[:-1], -1, self.group_size)
        g = g * torch.rsqrt(g.pow(2).mean(-1, keepdim=True) + self.eps)
        return g.reshape(shape) * self.weight
