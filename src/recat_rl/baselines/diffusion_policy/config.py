"""``DiffusionConfig``: the sizes of the Diffusion Policy baseline, and its presets.

One table, :data:`DIFFUSION_PRESETS` (``paper``, ``small``, ``tiny``, as ReCAT's
:data:`~recat_rl.modules.configuration.PRESETS`), builds both parts:
:class:`~recat_rl.baselines.diffusion_policy.policy.DPObservationEncoder` (a ResNet-18 per camera
and a proprioception MLP) and
:class:`~recat_rl.baselines.diffusion_policy.decoder.DiffusionDecoder` (the 1-D U-Net).
``PolicyConfig(policy="diffusion", preset=name)`` builds ``DIFFUSION_PRESETS[name]`` with the
configuration's camera resolution (``encoder.image_size``) and ``decoder.decoder_steps``.

Examples:
    >>> DIFFUSION_PRESETS["paper"].dims, DIFFUSION_PRESETS["paper"].execute
    ((256, 512, 1024), 8)
    >>> diffusion_preset("huge")
    Traceback (most recent call last):
    ...
    ValueError: name: unknown preset 'huge'; expected one of ['paper', 'small', 'tiny']
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DiffusionConfig:
    """Sizes and sampling of a Diffusion Policy (defaults: the paper's)."""

    image_size: int = 224
    """camera resolution"""
    resnet_width: int = 64
    """width of the first ResNet-18 stage (512 features per camera at 64)"""
    resnet_stem: str = "imagenet"
    """ResNet stem: imagenet (7x7 stride 2 + max pool, for 224 px) or cifar (3x3, small images)"""
    share_cameras: bool = False
    """one ResNet for every camera (False: one per camera, Chi et al.'s)"""
    state_width: int = 64
    """width of the proprioception MLP"""
    horizon: int = 16
    """K: actions per chunk (a multiple of 2^(len(dims) - 1))"""
    dims: tuple[int, ...] = (256, 512, 1024)
    """U-Net channel widths per level"""
    kernel_size: int = 5
    """U-Net temporal kernel"""
    num_groups: int = 8
    """GroupNorm groups of the U-Net"""
    step_dim: int = 256
    """width of the diffusion-step embedding"""
    execute: int = 8
    """k: actions executed per chunk"""
    num_steps: int = 10
    """DDIM steps per sampled chunk"""
    decoder_steps: int | None = 16
    """chunks per episode row in each loss (None: every step)"""


DIFFUSION_PRESETS: dict[str, DiffusionConfig] = {
    # ResNet-18 (width 64, ImageNet stem) per camera at 224 px, 512 features each; U-Net
    # (256, 512, 1024)
    "paper": DiffusionConfig(),
    # same structure, CPU-sized: width 16, 3x3 stem for 64 px images
    "small": DiffusionConfig(
        image_size=64, resnet_width=16, resnet_stem="cifar", state_width=32,
        dims=(64, 128, 256), step_dim=64,
    ),
    # tests and the CPU demo: width 8 at 32 px
    "tiny": DiffusionConfig(
        image_size=32, resnet_width=8, resnet_stem="cifar", state_width=16,
        dims=(32, 64, 128), step_dim=32,
    ),
}  # fmt: skip
"""Diffusion Policy's presets by name."""


def diffusion_preset(name: str) -> DiffusionConfig:
    """``DIFFUSION_PRESETS[name]``; an unknown name is a ``ValueError`` listing the known ones."""
    if name not in DIFFUSION_PRESETS:
        raise ValueError(
            f"name: unknown preset {name!r}; expected one of {sorted(DIFFUSION_PRESETS)}"
        )
    return DIFFUSION_PRESETS[name]
