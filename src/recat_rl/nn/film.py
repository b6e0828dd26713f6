"""FiLM: feature-wise affine modulation of tokens by a conditioning vector.

``y = (1 + gamma(c)) * x + beta(c)`` with ``[gamma, beta] = W c + b``. ``W`` and ``b`` start at
zero, so a fresh FiLM is the identity and the conditioning is learned from there (the paper's
``gamma(l) * Q + beta(l)`` with ``gamma`` parametrised around 1).

Examples:
    >>> import torch
    >>> film = FiLM(dim=8, cond_dim=4)
    >>> x, c = torch.randn(2, 3, 8), torch.randn(2, 4)
    >>> film(x, c).shape
    torch.Size([2, 3, 8])
    >>> torch.equal(film(x, c), x)  # identity at initialisation
    True
"""

from __future__ import annotations

import torch
from torch import nn

from recat_rl.ops._checks import check_shape


class FiLM(nn.Module):
    """``x [N, M, dim], c [N, cond_dim] -> (1 + gamma(c)) * x + beta(c)``, per row ``N``."""

    def __init__(self, dim: int, cond_dim: int) -> None:
        super().__init__()
        self.dim, self.cond_dim = dim, cond_dim
        self.proj = nn.Linear(cond_dim, 2 * dim)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        check_shape("x", x, (None, None, self.dim), ("N", "M", "dim"))
        check_shape("c", c, (x.shape[0], self.cond_dim), ("N", "cond_dim"))
        gamma, beta = self.proj(c).unsqueeze(1).chunk(2, dim=-1)
        return (1 + gamma) * x + beta

    def extra_repr(self) -> str:
        return f"dim={self.dim}, cond_dim={self.cond_dim}"
