"""The Mamba-2 mixer (Dao & Gu 2024) around the SSD kernel.

Layer: ``in_proj(x) -> [z, x, B, C, dt]``; a short causal depthwise conv + SiLU over
``[x, B, C]``; ``dt = softplus(dt + dt_bias)``; ``A = -exp(A_log)``; the SSD scan
(:mod:`recat_rl.ops.ssd`) with the ``D`` skip; ``GatedRMSNorm(y, z)``; ``out_proj``.
State: ``"ssm" [H, P, N]`` and ``"conv" [conv_size - 1, d_inner + 2 G N]``.

Examples:
    >>> import torch
    >>> mixer = Mamba2(d_model=32, d_state=16, head_dim=16)
    >>> x = torch.randn(2, 10, 32)
    >>> y, state = mixer(x)
    >>> y_last, _ = mixer.step(x[:, -1], mixer(x[:, :-1])[1])
    >>> torch.allclose(y_last, y[:, -1], atol=1e-5)
    True
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from recat_rl.nn.mixers.base import Mixer, StateShapes
from recat_rl.nn.mixers.conv import ShortConv
from recat_rl.nn.mixers.norm import GatedRMSNorm
from recat_rl.ops._checks import check_chunk_size
from recat_rl.ops.ssd import ssd_chunked


def init_dt_bias(heads: int, dt_min: float = 1e-3, dt_max: float = 0.1) -> torch.Tensor:
    """Bias whose softplus is log-uniform in ``[dt_min, dt_max]`` (Mamba's initialisation)."""
    dt = torch.exp(torch.rand(heads) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
    return dt + torch.log(-torch.expm1(-dt))  # inverse softplus


def inner_width(d_model: int, d_inner: int | None, expand: int, head_dim: int) -> int:
    """The inner width ``d_inner`` (default ``expand * d_model``), a multiple of ``head_dim``."""
    d_inner = expand * d_model if d_inner is None else d_inner
    if d_inner % head_dim:
        raise ValueError(f"d_inner: expected a multiple of head_dim={head_dim}, got {d_inner}")
    return d_inner


def head_multiples(d_model: int, head_dim: int) -> list[int]:
    """Inner widths ``head_dim * i`` up to ``8 * d_model``: the widths a head layout allows."""
    return [head_dim * i for i in range(1, 8 * d_model // head_dim + 1)]


class Mamba2(Mixer):
    """Mamba-2 mixer; see the module docstring. ``d_inner = expand * d_model`` unless given."""

    rule = "mamba2"
    width_option = "d_inner"
    example_options: ClassVar[dict[int, dict[str, Any]]] = {
        32: dict(d_state=16, head_dim=8),
        64: dict(d_state=16, head_dim=16),
        128: dict(d_state=16, head_dim=32, expand=1),
        256: dict(d_state=64, head_dim=64),
    }

    def __init__(
        self,
        d_model: int,
        *,
        d_state: int = 128,
        head_dim: int = 64,
        d_inner: int | None = None,
        expand: int = 2,
        n_groups: int = 1,
        conv_size: int = 4,
        chunk_size: int | None = None,
        bias: bool = False,
    ) -> None:
        super().__init__(d_model)
        d_inner = inner_width(d_model, d_inner, expand, head_dim)
        check_chunk_size(chunk_size)
        self.d_state, self.head_dim, self.d_inner = d_state, head_dim, d_inner
        self.n_heads, self.n_groups, self.chunk_size = d_inner // head_dim, n_groups, chunk_size
        if self.n_heads % n_groups:
            raise ValueError(
                f"n_groups: expected a divisor of n_heads={self.n_heads}, got {n_groups}"
            )
        conv_dim = d_inner + 2 * n_groups * d_state
        self.in_proj = nn.Linear(d_model, d_inner + conv_dim + self.n_heads, bias=bias)
        self.conv = ShortConv(conv_dim, conv_size)
        self.dt_bias = nn.Parameter(init_dt_bias(self.n_heads))
        self.A_log = nn.Parameter(torch.log(torch.empty(self.n_heads).uniform_(1, 16)))
        self.D = nn.Parameter(torch.ones(self.n_heads))
        self.norm = GatedRMSNorm(d_inner, group_size=d_inner // n_groups)
        self.out_proj = nn.Linear(d_inner, d_model, bias=bias)

    @classmethod
    def width_values(cls, d_model: int, options: dict) -> list[int]:
        """Valid values of :attr:`width_option` (multiples of ``head_dim``)."""
        return head_multiples(d_model, options.get("head_dim", 64))

    def state_shapes(self) -> StateShapes:
        return {
            "ssm": ((self.n_heads, self.head_dim, self.d_state), None),
            "conv": ((self.conv.kernel_size - 1, self.conv.channels), None),
        }

    def _split(self, zxbcdt: torch.Tensor):
        d, gn = self.d_inner, self.n_groups * self.d_state
        return torch.split(zxbcdt, [d, d + 2 * gn, self.n_heads], dim=-1)

    def _heads(self, xbc: torch.Tensor):
        """``[.., d_inner + 2GN] -> x [.., H, P], B, C [.., G, N]`` (a group's heads share its
        ``B`` and ``C``; the kernels take them per group)."""
        d, gn = self.d_inner, self.n_groups * self.d_state
        x, B, C = torch.split(xbc, [d, gn, gn], dim=-1)
        lead = x.shape[:-1]
        B, C = (t.reshape(*lead, self.n_groups, self.d_state) for t in (B, C))
        return x.reshape(*lead, self.n_heads, self.head_dim), B, C

    def _out(self, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.out_proj(self.norm(y.flatten(-2), z))

    def _forward(self, x, state, reset):
        z, xbc, dt = self._split(self.in_proj(x))
        xbc, conv_state = self.conv(xbc, state["conv"], reset)
        xs, B, C = self._heads(F.silu(xbc))
        dt = F.softplus(dt + self.dt_bias)
        y, ssm = ssd_chunked(
            xs,
            dt,
            -self.A_log.exp(),
            B,
            C,
            D=self.D,
            state=state["ssm"],
            reset=reset,
            chunk_size=self.chunk_size,
        )
        new = TensorDict(
            {"ssm": ssm.to(state["ssm"].dtype), "conv": conv_state}, batch_size=state.batch_size
        )
        return self._out(y.to(x.dtype), z), new

    def _step(self, x, state):
        y, new = self.step_entries(x, state)
        return y, TensorDict(new, batch_size=state.batch_size)

    def step_entries(self, x, state):
        """One step written out for speed (the math of ``ssd_step``, heads batched, the group's
        ``B``/``C`` broadcast instead of repeated, a fused RMS norm): ``h = exp(dt A) h +
        dt x B^T``, ``y = h C + D x``."""
        n, H, P, N, G = x.shape[0], self.n_heads, self.head_dim, self.d_state, self.n_groups
        h0 = state["ssm"]
        z, xbc, dt = self._split(self.in_proj(x))
        xbc, conv_state = self.conv.step(xbc, state["conv"])
        xs, B, C = torch.split(F.silu(xbc), [self.d_inner, G * N, G * N], dim=-1)
        if h0.dtype != x.dtype:  # the state accumulates in its own (float32/64) dtype
            xs, B, C, dt = (t.to(h0.dtype) for t in (xs, B, C, dt))
        dt = F.softplus(dt + self.dt_bias).view(n, G, H // G, 1, 1)
        xs = xs.view(n, G, H // G, P, 1)
        h = h0.view(n, G, H // G, P, N) * torch.exp(dt * -self.A_log.exp().view(G, H // G, 1, 1))
        h = torch.addcmul(h, xs * dt, B.view(n, G, 1, 1, N))
        y = torch.linalg.vecdot(h.view(n, G, -1, N), C.view(n, G, 1, N)).view(n, H, P)
        y = torch.addcmul(y, xs.view(n, H, P), self.D.unsqueeze(-1)).to(x.dtype).flatten(-2)
        g = (y * F.silu(z)).view(n, G, -1)  # GatedRMSNorm, fused per group
        y = F.rms_norm(g, (g.shape[-1],), eps=self.norm.eps).view(n, -1) * self.norm.weight
        return self.out_proj(y), {"ssm": h.view(n, H, P, N), "conv": conv_state}
