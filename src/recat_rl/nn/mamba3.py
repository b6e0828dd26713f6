"""The Mamba-3 (SISO) mixer (Lahoti et al. 2026) around the Mamba-3 kernel.

Layer: ``in_proj(x) -> [z, x, B, C, dt, lam, theta]``; no short conv; ``B`` and ``C`` are
RMS-normalised (QK-norm style) and get a learned per-head bias (initialised to 1);
``dt = softplus(dt + dt_bias)``, ``lam = sigmoid(.)`` (trapezoid gate), ``theta`` the
data-dependent rotation rate; the exponential-trapezoidal scan (:mod:`recat_rl.ops.mamba3`) with
the ``D`` skip; ``GatedRMSNorm(y, z)``; ``out_proj``. MIMO is not implemented.
State: ``"ssm" [H, P, N]``, ``"angle" [H, N/2]``, ``"prev_b" [H, N]``, ``"prev_x" [H, P]``.

Examples:
    >>> import torch
    >>> mixer = Mamba3(d_model=32, d_state=16, head_dim=16)
    >>> x = torch.randn(2, 10, 32)
    >>> y, state = mixer(x)
    >>> y_last, _ = mixer.step(x[:, -1], mixer(x[:, :-1])[1])
    >>> torch.allclose(y_last, y[:, -1], atol=1e-5)
    True
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from recat_rl.nn.mamba2 import head_multiples, init_dt_bias, inner_width
from recat_rl.nn.mixer import Mixer, StateShapes
from recat_rl.nn.norm import GatedRMSNorm
from recat_rl.ops.mamba3 import Mamba3State, mamba3_chunked, mamba3_step


class Mamba3(Mixer):
    """Mamba-3 SISO mixer; see the module docstring."""

    rule = "mamba3"
    width_option = "d_inner"

    def __init__(
        self,
        d_model: int,
        *,
        d_state: int = 128,
        head_dim: int = 64,
        d_inner: int | None = None,
        expand: int = 2,
        chunk_size: int = 64,
        bias: bool = False,
    ) -> None:
        super().__init__(d_model)
        d_inner = inner_width(d_model, d_inner, expand, head_dim)
        if d_state % 2:
            raise ValueError(f"d_state: expected an even number (rotation pairs), got {d_state}")
        self.d_state, self.head_dim, self.d_inner = d_state, head_dim, d_inner
        self.n_heads, self.chunk_size = d_inner // head_dim, chunk_size
        H, N = self.n_heads, d_state
        self._sizes = [d_inner, d_inner, N, N, H, H, H * N // 2]
        self.in_proj = nn.Linear(d_model, sum(self._sizes), bias=bias)
        self.b_norm, self.c_norm = nn.RMSNorm(N, eps=1e-6), nn.RMSNorm(N, eps=1e-6)
        self.b_bias, self.c_bias = nn.Parameter(torch.ones(H, N)), nn.Parameter(torch.ones(H, N))
        self.dt_bias = nn.Parameter(init_dt_bias(H))
        self.A_log = nn.Parameter(torch.log(torch.empty(H).uniform_(1, 16)))
        self.D = nn.Parameter(torch.ones(H))
        self.norm = GatedRMSNorm(d_inner)
        self.out_proj = nn.Linear(d_inner, d_model, bias=bias)

    @classmethod
    def width_values(cls, d_model: int, options: dict) -> list[int]:
        """Valid values of :attr:`width_option` (multiples of ``head_dim``)."""
        return head_multiples(d_model, options.get("head_dim", 64))

    def state_shapes(self) -> StateShapes:
        H, P, N = self.n_heads, self.head_dim, self.d_state
        return {
            "ssm": ((H, P, N), None),
            "angle": ((H, N // 2), None),
            "prev_b": ((H, N), None),
            "prev_x": ((H, P), None),
        }

    def _inputs(self, x: torch.Tensor):
        z, xs, B, C, dt, lam, theta = torch.split(self.in_proj(x), self._sizes, dim=-1)
        lead, H = x.shape[:-1], self.n_heads
        B = self.b_norm(B).unsqueeze(-2) + self.b_bias  # [.., H, N]
        C = self.c_norm(C).unsqueeze(-2) + self.c_bias
        kernel_in = dict(
            x=xs.reshape(*lead, H, self.head_dim),
            dt=F.softplus(dt + self.dt_bias),
            A=-self.A_log.exp(),
            B=B,
            C=C,
            lam=torch.sigmoid(lam),
            theta=theta.reshape(*lead, H, self.d_state // 2),
        )
        return z, kernel_in

    def _new_state(self, s: Mamba3State, like: TensorDict) -> TensorDict:
        return TensorDict(s._asdict(), batch_size=like.batch_size).to(like["ssm"].dtype)

    def _forward(self, x, state, reset):
        z, kin = self._inputs(x)
        s0 = Mamba3State(state["ssm"], state["angle"], state["prev_b"], state["prev_x"])
        y, s = mamba3_chunked(**kin, D=self.D, state=s0, reset=reset, chunk_size=self.chunk_size)
        return self.out_proj(self.norm(y.flatten(-2).to(x.dtype), z)), self._new_state(s, state)

    def _step(self, x, state):
        z, kin = self._inputs(x)
        s0 = Mamba3State(state["ssm"], state["angle"], state["prev_b"], state["prev_x"])
        y, s = mamba3_step(**kin, state=s0, D=self.D)
        return self.out_proj(self.norm(y.flatten(-2).to(x.dtype), z)), self._new_state(s, state)
