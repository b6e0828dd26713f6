"""A ResNet-18-style image encoder trained from scratch (Diffusion Policy's vision backbone).

Structure (He et al. 2016, with Diffusion Policy's changes for training from scratch):

- stem: ``"imagenet"``: conv 7x7 / stride 2 -> GroupNorm -> ReLU -> max-pool 3x3 / stride 2
  (the standard ResNet-18 stem, for 96-224 px images); ``"cifar"``: conv 3x3 / stride 1 ->
  GroupNorm -> ReLU (for 32-64 px images, which the ImageNet stem would shrink to 1-2 px);
- four stages of ``blocks = (2, 2, 2, 2)`` BasicBlocks with widths ``(1, 2, 4, 8) * width``,
  stride 2 at the first block of stages 2-4; a BasicBlock is
  ``relu(GN(conv3x3(relu(GN(conv3x3(x))))) + shortcut(x))`` with a 1x1 conv + GN shortcut where
  the shape changes;
- every BatchNorm of ResNet is a ``GroupNorm(max(1, C // 16), C)`` (Diffusion Policy's choice:
  batch statistics interact badly with EMA weights and small batches);
- readout: ``"avgpool"`` (global average pool, ``out_dim = 8 * width``) or
  ``"spatial_softmax"`` (a 1x1 conv to ``num_keypoints`` maps, a softmax over the pixels of each
  map and the expected ``(x, y)`` in ``[-1, 1]``: ``out_dim = 2 * num_keypoints``).

``width=64`` with the ImageNet stem is ResNet-18's layout (11.2M parameters without its
classifier); ``width=8`` with the CIFAR stem is a CPU-cheap version of the same structure.

Examples:
    >>> import torch
    >>> net = ResNet18(width=8, stem="cifar")
    >>> net(torch.rand(2, 3, 32, 32)).shape, net.out_dim
    (torch.Size([2, 64]), 64)
    >>> kp = ResNet18(width=8, stem="cifar", readout="spatial_softmax", num_keypoints=16)
    >>> out = kp(torch.rand(2, 3, 32, 32))
    >>> out.shape, bool(out.abs().max() <= 1)
    (torch.Size([2, 32]), True)
    >>> sum(p.numel() for p in ResNet18(width=64).parameters())
    11176512
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

STEMS = ("imagenet", "cifar")
READOUTS = ("avgpool", "spatial_softmax")


def group_norm(channels: int) -> nn.GroupNorm:
    """Diffusion Policy's BatchNorm replacement: ``GroupNorm(max(1, C // 16), C)``."""
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    """``relu(GN(conv3x3(relu(GN(conv3x3(x, stride))))) + shortcut(x))``."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.norm1 = group_norm(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.norm2 = group_norm(out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                group_norm(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(h)) + self.shortcut(x))


class SpatialSoftmax(nn.Module):
    """``[N, C, H, W] -> [N, 2 * num_keypoints]``: the expected pixel position (in ``[-1, 1]``)
    under a softmax over each of ``num_keypoints`` learned 1x1-conv feature maps."""

    def __init__(self, in_channels: int, num_keypoints: int) -> None:
        super().__init__()
        self.keypoints = nn.Conv2d(in_channels, num_keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = self.keypoints(x)
        N, K, H, W = maps.shape
        attn = maps.flatten(2).softmax(dim=-1).view(N, K, H, W)
        ys = torch.linspace(-1.0, 1.0, H, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, W, device=x.device, dtype=x.dtype)
        ex = (attn.sum(dim=2) * xs).sum(dim=-1)  # [N, K]
        ey = (attn.sum(dim=3) * ys).sum(dim=-1)
        return torch.stack([ex, ey], dim=-1).flatten(1)


class ResNet18(nn.Module):
    """Images ``[N, 3, H, W]`` (float, any scale the caller chose) -> features ``[N, out_dim]``.

    Args:
        width: channels of the first stage (64 in ResNet-18); stage ``i`` has ``2^i * width``.
        stem: ``"imagenet"`` or ``"cifar"`` (see the module docstring).
        readout: ``"avgpool"`` or ``"spatial_softmax"``.
        num_keypoints: maps of the spatial-softmax readout.
        blocks: BasicBlocks per stage (``(2, 2, 2, 2)`` is ResNet-18).
        in_channels: image channels.
    """

    def __init__(
        self,
        width: int = 64,
        stem: str = "imagenet",
        readout: str = "avgpool",
        *,
        num_keypoints: int = 32,
        blocks: Sequence[int] = (2, 2, 2, 2),
        in_channels: int = 3,
    ) -> None:
        super().__init__()
        if stem not in STEMS:
            raise ValueError(f"stem: expected one of {list(STEMS)}, got {stem!r}")
        if readout not in READOUTS:
            raise ValueError(f"readout: expected one of {list(READOUTS)}, got {readout!r}")
        for name, value in (("width", width), ("num_keypoints", num_keypoints)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
        if not blocks or any(not isinstance(b, int) or b < 1 for b in blocks):
            raise ValueError(f"blocks: expected ints >= 1 per stage, got {blocks!r}")
        self.width, self.stem_kind, self.readout_kind = width, stem, readout
        if stem == "imagenet":
            self.stem = nn.Sequential(
                nn.Conv2d(in_channels, width, 7, 2, 3, bias=False),
                group_norm(width),
                nn.ReLU(),
                nn.MaxPool2d(3, 2, 1),
            )
        else:
            self.stem = nn.Sequential(
                nn.Conv2d(in_channels, width, 3, 1, 1, bias=False), group_norm(width), nn.ReLU()
            )
        stages, channels = [], width
        for i, n in enumerate(blocks):
            out = width * 2**i
            layers = [BasicBlock(channels, out, 2 if i > 0 else 1)]
            layers += [BasicBlock(out, out) for _ in range(n - 1)]
            stages.append(nn.Sequential(*layers))
            channels = out
        self.stages = nn.Sequential(*stages)
        if readout == "avgpool":
            self.readout: nn.Module = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
            self.out_dim = channels
        else:
            self.readout = SpatialSoftmax(channels, num_keypoints)
            self.out_dim = 2 * num_keypoints

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if not isinstance(images, torch.Tensor) or images.dim() != 4:
            got = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images)
            raise ValueError(f"images: expected shape [N, C, H, W], got {got}")
        return self.readout(self.stages(self.stem(images)))

    def extra_repr(self) -> str:
        return f"width={self.width}, stem={self.stem_kind!r}, readout={self.readout_kind!r}"
