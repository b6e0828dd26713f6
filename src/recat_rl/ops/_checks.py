"""Argument checks shared by the kernels: shape errors name the argument and the expected shape.

Nothing is broadcast silently: every kernel checks its inputs with these before computing.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

Dim = int | None  # None: any size


def _fmt(shape: Sequence[Dim], names: Sequence[str] | None) -> str:
    parts = []
    for i, d in enumerate(shape):
        label = names[i] if names is not None else "*"
        parts.append(label if d is None else f"{label}={d}")
    return "[" + ", ".join(parts) + "]"


def check_shape(
    name: str, t: torch.Tensor, shape: Sequence[Dim], names: Sequence[str] | None = None
) -> None:
    """Raise ``ValueError`` unless ``t`` has exactly ``len(shape)`` dims matching ``shape``."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name}: expected a tensor of shape {_fmt(shape, names)}, got {type(t)}")
    ok = t.dim() == len(shape) and all(
        d is None or d == s for d, s in zip(shape, t.shape, strict=False)
    )
    if not ok:
        raise ValueError(f"{name}: expected shape {_fmt(shape, names)}, got {tuple(t.shape)}")


def check_reset(reset: torch.Tensor | None, batch: int, time: int) -> None:
    """``reset`` must be ``None`` or a bool tensor ``[B, T]``."""
    if reset is None:
        return
    check_shape("reset", reset, (batch, time), ("B", "T"))
    if reset.dtype != torch.bool:
        raise ValueError(f"reset: expected dtype torch.bool, got {reset.dtype}")


TORCH_CHUNK_SIZE = 32
"""Steps per chunk of the torch kernels when a caller leaves ``chunk_size=None``. On a CPU,
chunks of 32 ran forward + backward fastest, or close to the fastest size, for every rule at
the PPO-minibatch, GAE-batch and 1,024-step shapes, and faster than the official 64 everywhere
but one (``benchmarks/chunk_size.py``, ``benchmarks/results/chunk_size.json``). The fast backends
keep their own default."""


def check_chunk_size(chunk_size: int | None) -> None:
    """``chunk_size`` must be a positive int, or ``None`` (the kernel's own)."""
    if chunk_size is None:
        return
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValueError(f"chunk_size: expected a positive int or None, got {chunk_size!r}")


def chunk_size_or_default(chunk_size: int | None, steps: int | None = None) -> int:
    """``chunk_size`` checked, or :data:`TORCH_CHUNK_SIZE` for ``None``; given the sequence's
    ``steps``, at most that many (at least 1): a sequence shorter than a chunk is one chunk of its
    own length, not padded to a full one (the chunked forms are exact for every chunk size, and
    a padded chunk costs a full chunk's work: TorchRL's shifted GAE hands over one-step pieces).

    Examples:
        >>> chunk_size_or_default(None), chunk_size_or_default(8), chunk_size_or_default(None, 5)
        (32, 8, 5)
    """
    check_chunk_size(chunk_size)
    size = TORCH_CHUNK_SIZE if chunk_size is None else chunk_size
    return size if steps is None else max(1, min(size, steps))


def segment_ids(reset: torch.Tensor | None, batch: int, time: int, device) -> torch.Tensor:
    """Episode index of every step: ``seg[b, t]`` = number of resets in ``[0, t]``.

    Steps ``s <= t`` belong to the same episode as ``t`` iff ``seg[b, s] == seg[b, t]``; the
    initial state belongs to episode 0, so it reaches ``t`` iff ``seg[b, t] == 0``.
    """
    if reset is None:
        return torch.zeros(batch, time, dtype=torch.long, device=device)
    return reset.long().cumsum(dim=1)
