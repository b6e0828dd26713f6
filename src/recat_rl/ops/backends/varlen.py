"""Resets as packed variable-length sequences, the way fla and mamba_ssm take them.

A batch ``[B, T]`` with resets is cut at every row start and every reset into pieces; the pieces
are packed into one batch-1 sequence ``[1, B*T]`` with ``cu_seqlens`` (the piece offsets, as in
FlashAttention's varlen API). The first piece of a row starts from the row's state unless the
row resets at ``t=0``; every other piece starts from zeros; a row's final state is that of its
last piece.

Examples:
    >>> import torch
    >>> reset = torch.tensor([[False, False, True, False], [True, False, False, False]])
    >>> vl = Varlen(reset)
    >>> vl.cu_seqlens.tolist(), vl.first.tolist(), vl.last.tolist()
    ([0, 2, 4, 8], [0, 2], [1, 2])
    >>> vl.initial(torch.tensor([[1.0], [2.0]])).flatten().tolist()  # row 1 resets at t=0
    [1.0, 0.0, 0.0]
"""

from __future__ import annotations

import torch


class Varlen:
    """The pieces of a ``reset [B, T]`` batch; see the module docstring."""

    def __init__(self, reset: torch.Tensor) -> None:
        B, T = reset.shape
        start = reset.clone()
        start[:, 0] = True
        flat = start.flatten()
        total = torch.tensor([B * T], device=reset.device)
        self.cu_seqlens = torch.cat([flat.nonzero().squeeze(1), total])
        piece = flat.long().cumsum(0) - 1
        rows = torch.arange(B, device=reset.device) * T
        self.first, self.last = piece[rows], piece[rows + T - 1]
        self.carries = ~reset[:, 0]  # the first piece starts from the row's state
        self.shape = (B, T)

    @property
    def pieces(self) -> int:
        """Number of packed sequences."""
        return self.cu_seqlens.numel() - 1

    def pack(self, t: torch.Tensor) -> torch.Tensor:
        """``[B, T, ...] -> [1, B*T, ...]``."""
        return t.reshape(1, -1, *t.shape[2:])

    def unpack(self, t: torch.Tensor) -> torch.Tensor:
        """``[1, B*T, ...] -> [B, T, ...]``."""
        return t.reshape(*self.shape, *t.shape[2:])

    def initial(self, state: torch.Tensor) -> torch.Tensor:
        """Per-piece initial states ``[pieces, ...]`` from the rows' ``state [B, ...]``."""
        keep = self.carries.view(-1, *(1,) * (state.dim() - 1))
        rows = torch.where(keep, state, torch.zeros((), dtype=state.dtype, device=state.device))
        out = state.new_zeros(self.pieces, *state.shape[1:])
        return out.index_copy(0, self.first, rows)

    def final(self, states: torch.Tensor) -> torch.Tensor:
        """The rows' final states ``[B, ...]`` from the per-piece ones ``[pieces, ...]``."""
        return states[self.last]
