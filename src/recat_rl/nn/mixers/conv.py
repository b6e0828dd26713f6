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
        """``x [B, T, C]``, ``state [B, K-1, C]`` -> ``(y [B, T, C], new state)``.

        Every window is first summed as if no episode began inside it (one fresh ``[B, T, C]``
        tensor, a multiply-add per lag on slices of ``x`` and ``state``); then the few windows
        that reach back across an episode start (the first ``K-1`` steps of every episode, and
        of the row when the carried inputs belong to another episode) are summed again with the
        other episode's inputs left out.
        """
        B, T, _ = x.shape
        K = self.kernel_size
        w = self.weight.to(x.dtype)
        carried = state.to(x.dtype)
        y = x * w[0] if self.bias is None else torch.addcmul(self.bias.to(x.dtype), x, w[0])
        for j in range(1, K):  # lag j: x[t - j], from the carried inputs while t < j
            if j < T:
                y[:, j:].addcmul_(x[:, : T - j], w[j])
            y[:, : min(j, T)].addcmul_(carried[:, K - 1 - j : K - 1 - j + min(j, T)], w[j])
        seg = segment_ids(reset, B, T, x.device)
        lag = torch.arange(K - 1, -1, -1, device=x.device)  # window slot k holds lag K-1-k
        b, t = (_segment_at(seg, torch.arange(T, device=x.device) - (K - 1)) != seg).nonzero(
            as_tuple=True
        )
        if b.numel():  # windows that cross an episode start: sum them again, masked
            s = t.unsqueeze(1) - lag  # [n, K] the steps each window reads
            keep = _segment_at(seg[b], s) == seg[b, t].unsqueeze(1)
            window = torch.where(
                (keep & (s >= 0)).unsqueeze(-1),
                x[b.unsqueeze(1), s.clamp(min=0)],
                torch.where(
                    keep.unsqueeze(-1), carried[b.unsqueeze(1), (K - 1 + s).clamp(0, K - 2)], 0.0
                ),
            )
            fixed = (window * w.flip(0)).sum(1)
            if self.bias is not None:
                fixed = fixed + self.bias.to(x.dtype)
            y = y.index_put((b, t), fixed)
        tail = torch.cat([carried, x], dim=1)[:, T:] if T < K - 1 else x[:, T - (K - 1) :]
        steps = torch.arange(T - (K - 1), T, device=x.device)
        same = (_segment_at(seg, steps) == seg[:, -1:]).unsqueeze(-1)
        return y, torch.where(same, tail, 0.0).to(state.dtype)

    def step(self, x: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [B, C]``, ``state [B, K-1, C]`` -> ``(y [B, C], new state)``."""
        window = torch.cat([state.to(x.dtype), x.unsqueeze(1)], dim=1)  # oldest ... newest
        w = self.weight.to(x.dtype).flip(0)  # align lag K-1 ... 0 with the window
        y = (window * w).sum(1)
        if self.bias is not None:
            y = y + self.bias.to(x.dtype)
        return y, window[:, 1:].to(state.dtype)


def _segment_at(seg: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """``seg`` (``[..., T]``) at ``steps`` (``[S]``, or one row of steps per row of ``seg``),
    with 0, the episode of the carried inputs, at negative steps."""
    index = steps.clamp(min=0).expand(*seg.shape[:-1], steps.shape[-1])
    return torch.where(steps >= 0, seg.gather(-1, index), 0)
