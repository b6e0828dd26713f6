"""A 1-D temporal U-Net over an action chunk, FiLM-conditioned (Diffusion Policy's denoiser).

``eps(X_t, t; c) -> [B, K, d_a]`` for a noisy chunk ``X_t [B, K, d_a]``, the diffusion step ``t``
and a conditioning vector ``c [B, cond_dim]`` (the observation features). Convolutions run over
the K time steps of the chunk with the action dimensions as channels.

- step embedding: ``e = MLP(sinusoid(s))`` of the step as a fraction of the schedule,
  ``s = t / T_train in [0, 1)`` (:class:`recat_rl.nn.decoder.transformer.TauEmbedding`, width
  ``step_dim``); the conditioning of every block is ``g = Mish([e, c])``;
- ``Conv1dBlock``: ``Mish(GroupNorm(Conv1d_k(x)))`` (``k = kernel_size``, same padding);
- ``ResidualBlock``: ``h = FiLM_g(Conv1dBlock(x))``, ``y = Conv1dBlock(h) + skip(x)``, where
  ``FiLM_g(h) = (1 + gamma(g)) * h + beta(g)`` per channel (:class:`recat_rl.nn.film.FiLM`,
  its projection re-initialised with ``nn.Linear``'s default as in Diffusion Policy, not at the
  identity: the observation features then get a gradient from the first step) and ``skip`` is a
  1x1 conv where the width changes;
- down path: for each width ``dims[i]`` two ResidualBlocks, the output kept as the skip of level
  ``i``, then (not at the last level) a stride-2 conv that halves K;
- middle: two ResidualBlocks at ``dims[-1]``;
- up path: for each level ``i = L-2 .. 0``: a stride-2 transposed conv that doubles K, the skip of
  level ``i`` concatenated on the channels, two ResidualBlocks down to ``dims[i]``;
- head: ``Conv1d_1(Conv1dBlock(h))`` back to ``d_a`` channels.

K must be a multiple of ``2^(L-1)`` (``L = len(dims)``): K=16 with three levels runs at 16, 8, 4.

Examples:
    >>> import torch
    >>> net = ConditionalUnet1D(action_dim=2, cond_dim=6, dims=(16, 32), step_dim=8)
    >>> x, c = torch.randn(3, 16, 2), torch.randn(3, 6)
    >>> net(x, torch.full((3,), 0.5), c).shape
    torch.Size([3, 16, 2])
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from recat_rl.nn.decoder.transformer import TauEmbedding
from recat_rl.nn.film import FiLM
from recat_rl.ops._checks import check_shape


class Conv1dBlock(nn.Sequential):
    """``Mish(GroupNorm(Conv1d(x)))`` over ``[N, C, K]``, length-preserving."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, groups: int) -> None:
        super().__init__(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(groups, out_channels),
            nn.Mish(),
        )


class ResidualBlock(nn.Module):
    """``Conv1dBlock(FiLM_g(Conv1dBlock(x))) + skip(x)`` over ``[N, C, K]``, ``g [N, cond_dim]``."""

    def __init__(
        self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, groups: int
    ) -> None:
        super().__init__()
        self.conv1 = Conv1dBlock(in_channels, out_channels, kernel_size, groups)
        self.film = FiLM(out_channels, cond_dim)
        self.film.proj.reset_parameters()  # conditioned from the start (FiLM starts at identity)
        self.conv2 = Conv1dBlock(out_channels, out_channels, kernel_size, groups)
        self.skip = (
            nn.Conv1d(in_channels, out_channels, 1)
            if in_channels != out_channels
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        h = self.film(self.conv1(x).transpose(1, 2), g).transpose(1, 2)
        return self.conv2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """The denoiser of the module docstring: ``(x [B, K, d_a], s [B], c [B, cond_dim])``.

    Args:
        action_dim: ``d_a`` (input and output channels).
        cond_dim: width of the conditioning ``c``.
        dims: channel widths of the levels (Diffusion Policy: ``(256, 512, 1024)``).
        kernel_size: temporal kernel of every conv (odd).
        num_groups: GroupNorm groups (must divide every width).
        step_dim: width of the step embedding.
    """

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        num_groups: int = 8,
        step_dim: int = 256,
    ) -> None:
        super().__init__()
        dims = tuple(dims)
        for name, value in (
            ("action_dim", action_dim),
            ("cond_dim", cond_dim),
            ("kernel_size", kernel_size),
            ("num_groups", num_groups),
            ("step_dim", step_dim),
        ):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
        if kernel_size % 2 == 0:
            raise ValueError(f"kernel_size: expected an odd int, got {kernel_size}")
        if not dims or any(not isinstance(d, int) or d < 1 or d % num_groups for d in dims):
            raise ValueError(
                f"dims: expected positive widths divisible by num_groups={num_groups}, got {dims}"
            )
        self.action_dim, self.cond_dim, self.dims = action_dim, cond_dim, dims
        g = step_dim + cond_dim

        def res(i: int, o: int) -> ResidualBlock:
            return ResidualBlock(i, o, g, kernel_size, num_groups)

        self.step_emb = TauEmbedding(step_dim)
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        channels = action_dim
        for i, d in enumerate(dims):
            self.down.append(nn.ModuleList([res(channels, d), res(d, d)]))
            if i < len(dims) - 1:
                self.downsample.append(nn.Conv1d(d, d, 3, stride=2, padding=1))
            channels = d
        self.mid = nn.ModuleList([res(channels, channels), res(channels, channels)])
        self.upsample = nn.ModuleList()
        self.up = nn.ModuleList()
        for i in reversed(range(len(dims) - 1)):
            self.upsample.append(nn.ConvTranspose1d(channels, channels, 4, stride=2, padding=1))
            self.up.append(nn.ModuleList([res(channels + dims[i], dims[i]), res(dims[i], dims[i])]))
            channels = dims[i]
        self.head = nn.Sequential(
            Conv1dBlock(channels, channels, kernel_size, num_groups),
            nn.Conv1d(channels, action_dim, 1),
        )

    @property
    def horizon_multiple(self) -> int:
        """K must be a multiple of this (one halving per level but the last)."""
        return 2 ** (len(self.dims) - 1)

    def forward(self, x: torch.Tensor, step: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """``x [B, K, d_a]``, ``step [B]`` float in ``[0, 1)``, ``cond [B, cond_dim]``."""
        check_shape("x", x, (None, None, self.action_dim), ("B", "K", "d_a"))
        B, K = x.shape[:2]
        if K % self.horizon_multiple:
            raise ValueError(
                f"x: the horizon K={K} must be a multiple of {self.horizon_multiple} "
                f"(one halving per level of dims={self.dims})"
            )
        check_shape("step", step, (B,), ("B",))
        check_shape("cond", cond, (B, self.cond_dim), ("B", "cond_dim"))
        g = F.mish(torch.cat([self.step_emb(step.to(x.dtype)), cond], dim=-1))
        h = x.transpose(1, 2)
        skips = []
        for i, blocks in enumerate(self.down):
            for block in blocks:
                h = block(h, g)
            if i < len(self.downsample):
                skips.append(h)
                h = self.downsample[i](h)
        for block in self.mid:
            h = block(h, g)
        for upsample, blocks in zip(self.upsample, self.up, strict=True):
            h = torch.cat([upsample(h), skips.pop()], dim=1)
            for block in blocks:
                h = block(h, g)
        return self.head(h).transpose(1, 2)

    def extra_repr(self) -> str:
        return f"action_dim={self.action_dim}, cond_dim={self.cond_dim}, dims={self.dims}"
