"""Gated DeltaNet mixer (Yang, Kautz & Hatamizadeh, "Gated Delta Networks", ICLR 2025).

The published layer, per head ``h`` with key dim ``K = head_dim`` and value dim
``V = head_dim * expand_v``::

    q, k, v = silu(ShortConv(W_q x)), silu(ShortConv(W_k x)), silu(ShortConv(W_v x))
    q, k    = q / |q|, k / |k|                                    (per head)
    alpha   = exp(-exp(A_log) * softplus(W_a x + dt_bias))       (one per head)
    beta    = sigmoid(W_b x)                                     (one per head)
    S_t     = alpha_t (I - beta_t k_t k_t^T) S_{t-1} + beta_t k_t v_t^T,   o_t = S_t^T q_t / sqrt(K)
    y       = W_o [RMSNorm(o_h) * weight * silu(W_g x)_h]_h

``forward`` runs :func:`~recat_rl.ops.gated_delta_rule.gated_delta_rule_chunked`, ``step`` runs
:func:`~recat_rl.ops.gated_delta_rule.gated_delta_rule_step`. State entries: ``"ssm"``
``[H, K, V]`` and ``"conv"`` ``[conv_size-1, 2*H*K + H*V]``: the q, k and v projections and their
depthwise short convs are computed as one projection and one conv over the concatenated
channels (the same function as three separate ones, in fewer ops), so one conv state holds the
last inputs of all three. Resets reach the conv and the kernel, so a reset at ``t`` gives
exactly what a fresh state gives.

Parameters grow linearly with ``head_dim`` at fixed ``num_heads`` (``width_option``): about
``5 * d_model * num_heads * head_dim`` for ``expand_v=1``.

Examples:
    >>> import torch
    >>> mixer = GatedDeltaNet(32, num_heads=2)
    >>> x = torch.randn(3, 10, 32)
    >>> y, state = mixer(x)
    >>> y.shape, state["ssm"].shape, state["conv"].shape
    (torch.Size([3, 10, 32]), torch.Size([3, 2, 16, 16]), torch.Size([3, 3, 96]))
    >>> y_t, _ = mixer.step(x[:, 0], mixer.init_state(3))
    >>> torch.allclose(y_t, y[:, 0], atol=1e-5)
    True
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from recat_rl.nn.mixers.base import Mixer, StateShapes
from recat_rl.nn.mixers.conv import ShortConv
from recat_rl.nn.mixers.norm import GatedRMSNorm
from recat_rl.ops._checks import check_chunk_size
from recat_rl.ops.gated_delta_rule import gated_delta_rule_chunked, gated_delta_rule_step
from recat_rl.ops.precision import compute_dtype

QK_NORM_EPS = 1e-6


def l2_normalize(x: torch.Tensor) -> torch.Tensor:
    """``x / sqrt(|x|^2 + eps)`` over the last dim (smooth at 0)."""
    return x * torch.rsqrt(x.pow(2).sum(-1, keepdim=True) + QK_NORM_EPS)


def decay_init(shape: int | tuple[int, ...], a_low: float, heads: int) -> tuple[nn.Parameter, ...]:
    """Mamba-style initialization of ``A_log [heads]`` (``A ~ U(a_low, 16)``) and of
    ``dt_bias [shape]`` (``softplus(dt_bias) ~ logU(1e-3, 1e-1)``)."""
    A = torch.empty(heads).uniform_(a_low, 16).clamp_min(1e-4)
    dt = torch.exp(torch.rand(shape) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
    dt = dt.clamp_min(1e-4)
    inv_softplus = dt + torch.log(-torch.expm1(-dt))
    return nn.Parameter(A.log()), nn.Parameter(inv_softplus)


class DeltaMixerBase(Mixer):
    """What Gated DeltaNet and Gated DeltaNet-2 share: q/k/v projections with short convs and
    SiLU, L2-normalized q/k, the state layout, and the per-head normed, gated output projection.

    Subclasses set ``chunked_kernel`` / ``step_kernel`` (called as ``kernel(q, k, v, *gates,
    ...)``) and ``output_gate``, and implement ``build_gates()`` (their parameters, including the
    output gate projection ``g_proj``) and ``gates(x)``.
    """

    width_option = "head_dim"
    chunked_kernel: Callable[..., tuple[torch.Tensor, torch.Tensor]]
    step_kernel: Callable[..., tuple[torch.Tensor, torch.Tensor]]
    output_gate: Callable[[torch.Tensor], torch.Tensor] = staticmethod(F.silu)

    def __init__(
        self,
        d_model: int,
        *,
        num_heads: int = 4,
        head_dim: int | None = None,
        expand_v: float = 1.0,
        conv_size: int = 4,
        chunk_size: int | None = None,
        norm_eps: float = 1e-6,
    ) -> None:
        super().__init__(d_model)
        if num_heads < 1:
            raise ValueError(f"num_heads: expected a positive int, got {num_heads}")
        head_dim = d_model // num_heads if head_dim is None else head_dim
        if head_dim < 1:
            raise ValueError(f"head_dim: expected a positive int, got {head_dim}")
        head_v_dim = head_dim * expand_v
        if head_v_dim < 1 or head_v_dim != int(head_v_dim):
            raise ValueError(
                f"expand_v: head_dim * expand_v must be a positive int, got {head_dim}*{expand_v}"
            )
        check_chunk_size(chunk_size)
        self.num_heads, self.head_dim, self.head_v_dim = num_heads, head_dim, int(head_v_dim)
        self.conv_size, self.chunk_size = conv_size, chunk_size
        self.key_dim, self.value_dim = num_heads * head_dim, num_heads * self.head_v_dim
        self.qkv_dims = [self.key_dim, self.key_dim, self.value_dim]
        self.qkv_proj = nn.Linear(d_model, sum(self.qkv_dims), bias=False)
        self.qkv_conv = ShortConv(sum(self.qkv_dims), conv_size, bias=False)
        self.o_norm = GatedRMSNorm(self.head_v_dim, eps=norm_eps)
        self.o_proj = nn.Linear(self.value_dim, d_model, bias=False)
        self.build_gates()

    @abc.abstractmethod
    def build_gates(self) -> None: ...

    @abc.abstractmethod
    def gates(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The kernel's gate arguments for ``x [..., D]`` (in the kernel's compute dtype)."""

    def state_shapes(self) -> StateShapes:
        return {
            "ssm": ((self.num_heads, self.head_dim, self.head_v_dim), None),
            "conv": ((self.conv_size - 1, sum(self.qkv_dims)), None),
        }

    def _heads(self, z: torch.Tensor, dim: int) -> torch.Tensor:
        return z.unflatten(-1, (self.num_heads, dim))

    def _mix(
        self, x: torch.Tensor, state: TensorDict, reset: torch.Tensor | None, step: bool
    ) -> tuple[torch.Tensor, TensorDict]:
        """Shared body of ``_forward`` (``x [B, T, D]``) and ``_step`` (``x [B, D]``)."""
        new = {}
        if step:
            qkv, new["conv"] = self.qkv_conv.step(self.qkv_proj(x), state["conv"])
        else:
            qkv, new["conv"] = self.qkv_conv(self.qkv_proj(x), state["conv"], reset)
        q, k, v = F.silu(qkv).split(self.qkv_dims, dim=-1)
        q, k = (l2_normalize(self._heads(z, self.head_dim)) for z in (q, k))
        v = self._heads(v, self.head_v_dim)
        if step:
            o, ssm = self.step_kernel(q, k, v, *self.gates(x), state["ssm"])
        else:
            o, ssm = self.chunked_kernel(
                q, k, v, *self.gates(x), state=state["ssm"], reset=reset, chunk_size=self.chunk_size
            )
        new["ssm"] = ssm.to(state["ssm"].dtype)
        gate = self.output_gate(self._heads(self.g_proj(x), self.head_v_dim))
        y = self.o_proj((self.o_norm(o) * gate).flatten(-2))
        return y, TensorDict(new, batch_size=[x.shape[0]], device=x.device)

    def _forward(self, x, state, reset):
        return self._mix(x, state, reset, step=False)

    def _step(self, x, state):
        y, new = self.step_entries(x, state)
        return y, TensorDict(new, batch_size=[x.shape[0]], device=x.device)

    def step_entries(self, x, state):
        """The step of ``_mix`` with fewer ops: q and k normalized in one call, the output
        norm as one fused ``rms_norm``; the update is the rule's step kernel."""
        n, H, K, V = x.shape[0], self.num_heads, self.head_dim, self.head_v_dim
        qkv, conv = self.qkv_conv.step(self.qkv_proj(x), state["conv"])
        qkv = F.silu(qkv)
        q, k = l2_normalize(qkv[:, : 2 * self.key_dim].view(n, 2, H, K)).unbind(1)
        v = qkv[:, 2 * self.key_dim :].view(n, H, V)
        o, ssm = self.step_kernel(q, k, v, *self.gates(x), state["ssm"])
        o = F.rms_norm(o, (V,), self.o_norm.weight, self.o_norm.eps)
        gate = self.output_gate(self.g_proj(x).view(n, H, V))
        y = self.o_proj((o * gate).flatten(-2))
        return y, {"ssm": ssm.to(state["ssm"].dtype), "conv": conv}

    def extra_repr(self) -> str:
        return (
            f"{super().extra_repr()}, num_heads={self.num_heads}, head_dim={self.head_dim}, "
            f"head_v_dim={self.head_v_dim}, conv_size={self.conv_size}"
        )


class GatedDeltaNet(DeltaMixerBase):
    """Gated DeltaNet mixer; see the module docstring. ``head_dim`` defaults to
    ``d_model // num_heads``; ``width_option = "head_dim"``."""

    rule = "gated_deltanet"
    example_options: ClassVar[dict[int, dict[str, Any]]] = {
        32: dict(num_heads=2),
        64: dict(num_heads=4),
    }
    chunked_kernel = staticmethod(gated_delta_rule_chunked)
    step_kernel = staticmethod(gated_delta_rule_step)

    def build_gates(self) -> None:
        H = self.num_heads
        self.a_proj = nn.Linear(self.d_model, H, bias=False)
        self.b_proj = nn.Linear(self.d_model, H, bias=False)
        self.A_log, self.dt_bias = decay_init(H, 0.0, H)
        self.g_proj = nn.Linear(self.d_model, self.value_dim, bias=False)

    def gates(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``log_alpha = -exp(A_log) softplus(W_a x + dt_bias)``, ``beta = sigmoid(W_b x)``."""
        ct = compute_dtype(x)
        a = self.a_proj(x).to(ct) + self.dt_bias.to(ct)
        log_alpha = -self.A_log.to(ct).exp() * F.softplus(a)
        return log_alpha, torch.sigmoid(self.b_proj(x).to(ct))
