"""Blocks: ``torch.nn.Module`` s on plain tensors (mixers, attention, norms, encoders, decoder).

``build_mixer(rule, d_model, **options)`` is the public way to make a memory mixer; every mixer
follows the contract of :class:`recat_rl.nn.mixers.base.Mixer`. ``param_budget=`` picks the rule's
width so that rules compare at matched parameter counts (the paper's protocol).

Examples:
    >>> import torch
    >>> mixer = build_mixer("mamba2", 64, d_state=16, head_dim=16)
    >>> y, state = mixer(torch.randn(2, 5, 64))
    >>> y.shape, sorted(state.keys())
    (torch.Size([2, 5, 64]), ['conv', 'ssm'])
    >>> a = build_mixer("mamba2", 64, d_state=16, head_dim=16)
    >>> b = build_mixer("mamba3", 64, d_state=16, head_dim=16, param_budget=count_parameters(a))
    >>> abs(count_parameters(b) / count_parameters(a) - 1) < 0.05
    True
"""

from __future__ import annotations

import importlib
import math

import torch
from torch import nn

from recat_rl.nn.mixers.base import Mixer

MIXERS: dict[str, str] = {
    "mamba2": "recat_rl.nn.mixers.mamba2:Mamba2",
    "mamba3": "recat_rl.nn.mixers.mamba3:Mamba3",
    "gated_deltanet": "recat_rl.nn.mixers.gated_deltanet:GatedDeltaNet",
    "gated_deltanet2": "recat_rl.nn.mixers.gated_deltanet2:GatedDeltaNet2",
    "attention": "recat_rl.nn.mixers.attention:CausalAttention",
}
"""Every memory mixer by rule name, as ``"module:Class"`` (imported on first use). Baselines add
theirs with :func:`register_mixer` (``import recat_rl.baselines`` adds ``lstm`` and ``gru``)."""


def register_mixer(rule: str, target: str) -> None:
    """Make ``build_mixer(rule, ...)`` build ``target`` (``"package.module:Class"``, a
    :class:`~recat_rl.nn.mixers.base.Mixer` subclass). Registering a taken name with another
    target is a ``ValueError``; registering the same pair again is a no-op.

    Examples:
        >>> register_mixer("mamba2", "recat_rl.nn.mixers.mamba2:Mamba2")  # already there
        >>> register_mixer("mamba2", "elsewhere:Other")
        Traceback (most recent call last):
        ...
        ValueError: rule: 'mamba2' is taken by recat_rl.nn.mixers.mamba2:Mamba2; pick another name
    """
    if ":" not in target:
        raise ValueError(f"target: expected 'package.module:Class', got {target!r}")
    if MIXERS.get(rule, target) != target:
        raise ValueError(f"rule: {rule!r} is taken by {MIXERS[rule]}; pick another name")
    MIXERS[rule] = target


def mixer_class(rule: str) -> type[Mixer]:
    """The class implementing ``rule``; unknown names list the known ones."""
    if rule not in MIXERS:
        raise ValueError(f"rule: unknown update rule {rule!r}; expected one of {sorted(MIXERS)}")
    module, name = MIXERS[rule].split(":")
    return getattr(importlib.import_module(module), name)


def count_parameters(module: nn.Module) -> int:
    """Number of parameters (all of them, trainable or not)."""
    return sum(p.numel() for p in module.parameters())


def parameter_counts(module: nn.Module) -> tuple[int, int]:
    """``(total, trainable)`` parameter counts of ``module``."""
    ps = list(module.parameters())
    return sum(p.numel() for p in ps), sum(p.numel() for p in ps if p.requires_grad)


def match_width(rule: str, d_model: int, param_budget: int, **options) -> dict:
    """Options for ``rule`` whose width option makes its parameter count closest to the budget.

    The width option is the class's ``width_option`` (e.g. ``d_inner`` for Mamba, ``num_heads``
    for DeltaNet); candidates come from its ``width_values``. Models are built on the meta
    device, so matching costs no memory.
    """
    cls = mixer_class(rule)
    key = cls.width_option
    if key in options:
        raise ValueError(f"{key}: is chosen by param_budget; pass one or the other, not both")
    best, best_gap = None, float("inf")
    with torch.device("meta"):
        for value in cls.width_values(d_model, options):
            try:
                n = count_parameters(cls(d_model, **options, **{key: value}))
            except ValueError:
                continue  # a width this layout does not allow
            if abs(n - param_budget) < best_gap:
                best, best_gap = value, abs(n - param_budget)
    if best is None:
        raise ValueError(f"param_budget: no width of {rule} fits d_model={d_model}, {options}")
    return {**options, key: best}


def _check_options(**options) -> None:
    for name, value in options.items():
        if isinstance(value, bool) or value is None or isinstance(value, str):
            continue
        if isinstance(value, int) and value < 1:
            raise ValueError(f"{name}: expected a positive int, got {value}")
        if isinstance(value, float) and not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name}: expected a positive finite float, got {value}")


def build_mixer(rule: str, d_model: int, *, param_budget: int | None = None, **options) -> Mixer:
    """Build the mixer for ``rule`` (``mamba2``, ``mamba3``, ``gated_deltanet``,
    ``gated_deltanet2``, ``attention``, and any registered by :func:`register_mixer`, such as the
    baselines' ``lstm`` / ``gru``); with ``param_budget``, at a matched parameter count.

    ``d_model``, ``param_budget`` and every int option (``d_state``, ``num_heads`` ...) must be
    positive, every float option positive and finite: ``d_state=0`` is a ``ValueError``, not a
    memory with an empty state."""
    _check_options(d_model=d_model, param_budget=param_budget, **options)
    if param_budget is not None:
        options = match_width(rule, d_model, param_budget, **options)
    return mixer_class(rule)(d_model, **options)


__all__ = [
    "MIXERS",
    "Mixer",
    "build_mixer",
    "count_parameters",
    "match_width",
    "mixer_class",
    "register_mixer",
]
