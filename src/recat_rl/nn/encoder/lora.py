"""Freezing and LoRA adaptation of backbones, with ``peft``.

LoRA replaces each target layer ``W`` by ``W x + (alpha / r) B A x`` with ``A [r, in]``,
``B [out, r]``, ``B = 0`` at the start (so adapting changes nothing until trained); only ``A``
and ``B`` train, every other parameter of the module is frozen. ``peft`` supports ``Linear``,
``Conv2d`` and ``Embedding`` targets; :func:`add_lora` adapts the module in place.

Examples:
    >>> import torch
    >>> from torch import nn
    >>> net = nn.Sequential(nn.Linear(4, 8), nn.GELU(), nn.Linear(8, 2))
    >>> x = torch.randn(3, 4)
    >>> before = net(x)
    >>> net = add_lora(net, targets=("0", "2"), rank=2)
    >>> torch.equal(net(x), before)  # B = 0 at the start
    True
    >>> sorted(n for n, p in net.named_parameters() if p.requires_grad)[:2]
    ['0.lora_A.default.weight', '0.lora_B.default.weight']
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn


def freeze(module: nn.Module) -> nn.Module:
    """Set ``requires_grad=False`` on every parameter of ``module``; returns it."""
    for p in module.parameters():
        p.requires_grad_(False)
    return module


def add_lora(
    module: nn.Module, targets: Sequence[str], rank: int, alpha: float | None = None
) -> nn.Module:
    """Freeze ``module`` and add rank-``rank`` LoRA adapters (``alpha`` defaults to ``rank``,
    i.e. scale 1) to the submodules named (or ending in) ``targets``; returns ``module``."""
    if rank < 1:
        raise ValueError(f"rank: expected a positive int, got {rank}")
    if not targets:
        raise ValueError("targets: expected at least one submodule name")
    from peft import LoraConfig, inject_adapter_in_model

    config = LoraConfig(
        r=rank, lora_alpha=rank if alpha is None else alpha, target_modules=list(targets)
    )
    inject_adapter_in_model(config, module)
    for name, p in module.named_parameters():
        p.requires_grad_("lora_" in name)
    return module
