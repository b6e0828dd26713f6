"""Short causal depthwise convolution over time with a carried state, as used by Mamba-2 and
(Gated) DeltaNet in front of their scans.

``y_t = sum_{j=0}^{K-1} w_j * x_{t-j} + b`` per channel; inputs before ``t`` come from the carried
``conv_state`` (the last ``K-1`` inputs) and never cross a ``reset`` (episode) boundary.

Examples:
    >>> import torch
    >>> conv = ShortConv(channels=8, kernel_size=4)
    >>> x = torch.randn(2, 10, 8)
    >>> y, s = conv(x, conv.init_state(2))
    >>> y.shape, s.shape
    (torch.Size([2, 10, 8]), torch.Size([2, 3, 8]))
"""

from __future__ import annotations

import torch
from torch import nn

from recat_rl.ops._checks import segment_ids


class ShortConv(nn.Module):
    """Depthwise causal conv with state ``[B, K-1, C]``; see module docstring."""

    def __init__(self, channels: int, kernel_size: int = 4, bias: bool = True) -> None:
        super().__init__()
        if kernel_size < 1:
            raise ValueError(f"kernel_size: expected >= 1, got {kernel_size}")
        self.channels, self.kernel_size = channels, kernel_size
        self.weight = nn.Parameter(torch.empty(kernel_size, channels))  # weight[j]: tap at lag j
        self.bias = nn.Parameter(torch.zeros(channels)) if bias else None
        nn.init.uniform_(self.weight, -(kernel_size**-0.5), kernel_size**-0.5)

    def init_state(self, batch_size: int, device=None, dtype=torch.float32) -> torch.Tensor:
        return torch.zeros(
            batch_size, self.kernel_size - 1, self.channels, device=device, dtype=dtype
        )

    def forward(
        self, x: torch.Tensor, state: torch.Tensor, reset: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [B, T, C]``, ``state [B, K-1, C]`` -> ``(y [B, T, C], new state)``."""
        B, T, _ = x.shape
        K = self.kernel_size
        xp = torch.cat([state.to(x.dtype), x], dim=1)  # [B, K-1+T, C]
        seg = segment_ids(reset, B, T, x.device)
        segp = torch.cat([seg.new_zeros(B, K - 1), seg], dim=1)  # the carried inputs: episode 0
        w = self.weight.to(x.dtype)
        y = x * w[0]
        for j in range(1, K):
            same = (segp[:, K - 1 - j : K - 1 - j + T] == seg).unsqueeze(-1)
            y = y + torch.where(same, xp[:, K - 1 - j : K - 1 - j + T], 0.0) * w[j]
        if self.bias is not None:
            y = y + self.bias.to(x.dtype)
        tail = xp[:, T:]  # the last K-1 inputs
        tail = torch.where((segp[:, T:] == seg[:, -1:]).unsqueeze(-1), tail, 0.0)
        return y, tail.to(state.dtype)

    def step(self, x: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [B, C]``, ``state [B, K-1, C]`` -> ``(y [B, C], new state)``."""
        window = torch.cat([state.to(x.dtype), x.unsqueeze(1)], dim=1)  # oldest ... newest
        w = self.weight.to(x.dtype).flip(0)  # align lag K-1 ... 0 with the window
        y = (window * w).sum(1)
        if self.bias is not None:
            y = y + self.bias.to(x.dtype)
        return y, window[:, 1:].to(state.dtype)
