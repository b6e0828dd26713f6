"""Gated DeltaNet-2 mixer (Hatamizadeh et al. 2026, "Decoupling Erase and Write").

The layer as published (NVlabs' reference, also flash-linear-attention's ``GatedDeltaNet2``): the
Gated DeltaNet skeleton (:mod:`recat_rl.nn.mixers.gated_deltanet`: q/k/v projections with short convs
and SiLU, L2-normalized q/k, per-head RMSNorm with an output gate, out projection), with
channel-wise gates in place of the scalar ``alpha`` and ``beta``::

    g = -exp(A_log_h) * softplus(W_f2 W_f1 x + dt_bias)     (log decay per key channel, [H, K];
                                                             W_f1: D -> V, W_f2: V -> H*K)
    b = sigmoid(W_b x)                                       (erase gate per key channel, [H, K])
    w = sigmoid(W_w x)                                       (write gate per value channel, [H, V])
    S_t = (I - k_t (b_t*k_t)^T) Diag(exp(g_t)) S_{t-1} + k_t (w_t*v_t)^T,   o_t = S_t^T q_t / sqrt(K)
    y = W_o [RMSNorm(o_h) * weight * sigmoid(W_g2 W_g1 x + c)_h]_h    (low-rank output gate)

``forward`` runs :func:`~recat_rl.ops.gated_delta_rule2.gated_delta_rule2_chunked`, ``step``
:func:`~recat_rl.ops.gated_delta_rule2.gated_delta_rule2_step`. State entries as in Gated
DeltaNet: ``"ssm" [H, K, V]`` and ``"conv" [conv_size-1, 2*H*K + H*V]`` (one short conv over the
concatenated q, k, v channels). ``width_option = "head_dim"``: parameters grow about linearly with it.

Examples:
    >>> import torch
    >>> mixer = GatedDeltaNet2(32, num_heads=2)
    >>> x = torch.randn(3, 10, 32)
    >>> y, state = mixer(x)
    >>> y.shape, state["ssm"].shape, state["conv"].shape
    (torch.Size([3, 10, 32]), torch.Size([3, 2, 16, 16]), torch.Size([3, 3, 96]))
    >>> y_t, _ = mixer.step(x[:, 0], mixer.init_state(3))
    >>> torch.allclose(y_t, y[:, 0], atol=1e-5)
    True
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from recat_rl.nn.mixers.gated_deltanet import DeltaMixerBase, decay_init
from recat_rl.ops.gated_delta_rule2 import gated_delta_rule2_chunked, gated_delta_rule2_step
from recat_rl.ops.precision import compute_dtype


class GatedDeltaNet2(DeltaMixerBase):
    """Gated DeltaNet-2 mixer; see the module docstring. Same options as
    :class:`~recat_rl.nn.mixers.gated_deltanet.GatedDeltaNet`."""

    rule = "gated_deltanet2"
    example_options: ClassVar[dict[int, dict[str, Any]]] = {
        32: dict(num_heads=2),
        64: dict(num_heads=4),
    }
    chunked_kernel = staticmethod(gated_delta_rule2_chunked)
    step_kernel = staticmethod(gated_delta_rule2_step)
    output_gate = staticmethod(torch.sigmoid)

    def build_gates(self) -> None:
        D, Vd = self.d_model, self.head_v_dim
        self.f_proj = nn.Sequential(
            nn.Linear(D, Vd, bias=False), nn.Linear(Vd, self.key_dim, bias=False)
        )
        self.b_proj = nn.Linear(D, self.key_dim, bias=False)
        self.w_proj = nn.Linear(D, self.value_dim, bias=False)
        self.A_log, self.dt_bias = decay_init(self.key_dim, 1.0, self.num_heads)
        self.g_proj = nn.Sequential(
            nn.Linear(D, Vd, bias=False), nn.Linear(Vd, self.value_dim, bias=True)
        )

    def gates(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``log_decay [..., H, K]``, ``erase [..., H, K]``, ``write [..., H, V]``."""
        ct = compute_dtype(x)
        f = self._heads(self.f_proj(x).to(ct) + self.dt_bias.to(ct), self.head_dim)
        log_decay = -self.A_log.to(ct).exp().unsqueeze(-1) * F.softplus(f)
        erase = torch.sigmoid(self._heads(self.b_proj(x).to(ct), self.head_dim))
        write = torch.sigmoid(self._heads(self.w_proj(x).to(ct), self.head_v_dim))
        return log_decay, erase, write
