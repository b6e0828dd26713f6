"""The Mamba-3 (SISO) mixer, as the official module (state-spaces/mamba ``modules/mamba3.py``).

The ``mamba3`` rule is the published one; the earlier variant of this project (one constant
``A`` per head, rotation angles per head, an unbounded angle, B/C norm eps 1e-6, a gated RMS
norm on the output) is not kept: nothing depends on it, and two forms under one name would make
results ambiguous. Layer, for ``H = d_inner / head_dim`` heads and ``S = num_rope_angles``::

    in_proj(x) -> [z, x, B, C, dd_dt, dd_A, trap, angles]    (d_inner, d_inner, N, N, H, H, H, S)
    dt = softplus(dd_dt + dt_bias)                          (dd_dt and angles projected in float64)
    A  = -max(heavy_tail(dd_A), A_floor),  heavy_tail(u) = 1 + u (u >= 0), 1 / (1 - u) (u < 0)
    B  = RMSNorm(B) + B_bias,  C = RMSNorm(C) + C_bias      (eps 1e-5; B, C shared by the heads,
                                                              biases per head, initialised to 1)
    y  = Mamba3Scan(x, dt, A, B, C, trap, angles, D)        (:mod:`recat_rl.ops.mamba3`)
    out = out_proj(y * silu(z))

``dt`` and ``A`` are computed in float32 (float64 for float64 input), as the official casts them.
``angles`` (the rotation rates) are shared by all heads; ``S = floor(rope_fraction * N / 2)``
pairs of channels rotate (``rope_fraction = 0.5``: ``N/4`` pairs, the official default), bounded
by ``pi tanh(.)`` in the kernel. ``backend`` picks the kernel (:mod:`recat_rl.ops.backends`;
default: automatic, ``RECAT_RL_BACKEND``). No short conv, no output norm (the official defaults
``is_outproj_norm=False``, SISO). MIMO is not implemented.
State: ``"ssm" [H, P, N]``, ``"angle" [H, S]``, ``"prev_b" [H, N]``, ``"prev_x" [H, P]``,
``"angle_lo" [H, S]`` (the rounding error of ``angle``: see :class:`~recat_rl.ops.mamba3.
Mamba3State`), all float32 (float64 for float64 input) whatever the input dtype.

Examples:
    >>> import torch
    >>> mixer = Mamba3(d_model=32, d_state=16, head_dim=16)
    >>> mixer.num_rope_angles
    4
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
from recat_rl.nn.mixers.mamba2 import head_multiples, init_dt_bias, inner_width
from recat_rl.ops._checks import check_chunk_size
from recat_rl.ops.backends import fast_kernel
from recat_rl.ops.mamba3 import (
    Mamba3State,
    mamba3_chunked,
    mamba3_step,
    split_angle,
    wrap_angle,
)
from recat_rl.ops.precision import compute_dtype

BC_NORM_EPS = 1e-5  # the official module's B/C RMSNorm eps


def heavy_tail(u: torch.Tensor) -> torch.Tensor:
    """``1 + u`` for ``u >= 0``, ``1 / (1 - u)`` for ``u < 0``: positive, C^1 at 0.

    Examples:
        >>> heavy_tail(torch.tensor([-1.0, 0.0, 2.0])).tolist()
        [0.5, 1.0, 3.0]
    """
    return u.clamp(min=0) + torch.reciprocal(1 - u.clamp(max=0))


def rope_angles(d_state: int, rope_fraction: float) -> int:
    """Number of rotation angles: ``floor(rope_fraction * d_state)`` rounded down to even, / 2."""
    if rope_fraction not in (0.5, 1.0):
        raise ValueError(
            f"rope_fraction: expected 0.5 or 1.0 (as the official), got {rope_fraction}"
        )
    rotated = int(d_state * rope_fraction)
    n = (rotated - rotated % 2) // 2
    if n < 1:
        raise ValueError(
            f"d_state: expected at least {int(2 / rope_fraction)} for one rotation pair at "
            f"rope_fraction={rope_fraction}, got {d_state}"
        )
    return n


class Mamba3(Mixer):
    """Mamba-3 SISO mixer; see the module docstring."""

    rule = "mamba3"
    width_option = "d_inner"
    example_options: ClassVar[dict[int, dict[str, Any]]] = {
        32: dict(d_state=16, head_dim=4),
        64: dict(d_state=16, head_dim=16),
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
        rope_fraction: float = 0.5,
        A_floor: float = 1e-4,
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        chunk_size: int | None = None,
        bias: bool = False,
        backend: str | None = None,
    ) -> None:
        super().__init__(d_model)
        d_inner = inner_width(d_model, d_inner, expand, head_dim)
        check_chunk_size(chunk_size)
        if d_state < 1 or d_state % 2:
            raise ValueError(f"d_state: expected a positive even number, got {d_state}")
        if A_floor <= 0:
            raise ValueError(f"A_floor: expected > 0, got {A_floor}")
        self.d_state, self.head_dim, self.d_inner = d_state, head_dim, d_inner
        self.n_heads, self.chunk_size, self.A_floor = d_inner // head_dim, chunk_size, A_floor
        self.backend = backend
        self.num_rope_angles = rope_angles(d_state, rope_fraction)
        H, N = self.n_heads, d_state
        self._sizes = [d_inner, d_inner, N, N, H, H, H, self.num_rope_angles]
        self.in_proj = nn.Linear(d_model, sum(self._sizes), bias=bias)
        self.B_norm = nn.RMSNorm(N, eps=BC_NORM_EPS)
        self.C_norm = nn.RMSNorm(N, eps=BC_NORM_EPS)
        self.B_bias, self.C_bias = nn.Parameter(torch.ones(H, N)), nn.Parameter(torch.ones(H, N))
        self.dt_bias = nn.Parameter(init_dt_bias(H, dt_min, dt_max))
        self.D = nn.Parameter(torch.ones(H))
        self.out_proj = nn.Linear(d_inner, d_model, bias=bias)

    @classmethod
    def width_values(cls, d_model: int, options: dict) -> list[int]:
        """Valid values of :attr:`width_option` (multiples of ``head_dim``)."""
        return head_multiples(d_model, options.get("head_dim", 64))

    def state_shapes(self) -> StateShapes:
        H, P, N, S = self.n_heads, self.head_dim, self.d_state, self.num_rope_angles
        return {
            "ssm": ((H, P, N), None),
            "angle": ((H, S), None),
            "prev_b": ((H, N), None),
            "prev_x": ((H, P), None),
            "angle_lo": ((H, S), None),
        }

    def _angle_inputs(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``dt`` and the rotation rates' pre-activations, projected in float64 (autocast off).

        The cumulative angle sums ``dt theta`` over the whole episode, so the float32 rounding
        of their projection, which differs between the chunked form's ``[T, D]`` product and
        the step's ``[1, D]`` products, would add up to a different angle in the two forms
        (1e-5 rad after 16,384 steps); in float64 they agree to 1e-12."""
        H, S = self.n_heads, self.num_rope_angles
        start = 2 * self.d_inner + 2 * self.d_state  # in_proj's tail: dd_dt, dd_A, trap, angles
        bias = None if self.in_proj.bias is None else self.in_proj.bias[start:].double()
        with torch.autocast(x.device.type, enabled=False):
            tail = F.linear(x.double(), self.in_proj.weight[start:].double(), bias)
        dd_dt, _, _, rates = tail.split([H, H, H, S], -1)
        return F.softplus(dd_dt + self.dt_bias.double()), rates

    def _inputs(self, x: torch.Tensor):
        z, xs, B, C, _, dd_A, trap, _ = torch.split(self.in_proj(x), self._sizes, -1)
        lead, H, ct = x.shape[:-1], self.n_heads, compute_dtype(x)
        dt, angles = self._angle_inputs(x)
        kernel_in = dict(
            x=xs.reshape(*lead, H, self.head_dim),
            dt=dt,
            A=-heavy_tail(dd_A.to(ct)).clamp(min=self.A_floor),
            B=self.B_norm(B).unsqueeze(-2) + self.B_bias,  # [.., H, N]
            C=self.C_norm(C).unsqueeze(-2) + self.C_bias,
            trap=trap,
            angles=angles.unsqueeze(-2).expand(*lead, H, self.num_rope_angles),
        )  # dt and angles float64: they set the angle's precision only (ops.mamba3)
        return z, kernel_in

    def _out(self, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.out_proj(y.flatten(-2) * F.silu(z))

    @staticmethod
    def _state(state: TensorDict) -> Mamba3State:
        return Mamba3State(*(state[k] for k in Mamba3State._fields))

    def _forward(self, x, state, reset):
        z, kin = self._inputs(x)
        y, s = mamba3_chunked(
            **kin,
            D=self.D,
            state=self._state(state),
            reset=reset,
            chunk_size=self.chunk_size,
            backend=self.backend,
        )
        return self._out(y, z), TensorDict(s._asdict(), batch_size=state.batch_size)

    def _step(self, x, state):
        y, new = self.step_entries(x, state)
        return y, TensorDict(new, batch_size=state.batch_size)

    def step_entries(self, x, state):
        """One step written out for speed, the math of :func:`~recat_rl.ops.mamba3.mamba3_step`
        (``B`` and ``C`` normalised and rotated together, ``cos``/``sin`` once, the two
        outer products as ``addcmul``); on a fast backend, its step kernel."""
        if fast_kernel("mamba3", "step", self.backend, x) is not None:
            z, kin = self._inputs(x)
            y, s = mamba3_step(**kin, state=self._state(state), D=self.D, backend=self.backend)
            return self._out(y, z), s._asdict()
        n, H, P, N, S = x.shape[0], self.n_heads, self.head_dim, self.d_state, self.num_rope_angles
        ssm = state["ssm"]
        cd = compute_dtype(x, ssm)  # float32 (float64 for float64 input), as mamba3_step's
        z, xs, BC, _, dd_A, trap, _ = torch.split(
            self.in_proj(x), [self.d_inner, self.d_inner, 2 * N, H, H, H, S], -1
        )
        dt64, rates = self._angle_inputs(x)
        BC = F.rms_norm(BC.view(n, 2, 1, N), (N,), eps=BC_NORM_EPS)
        weight = torch.stack([self.B_norm.weight, self.C_norm.weight]).unsqueeze(1)  # [2,1,N]
        bias = torch.stack([self.B_bias, self.C_bias])  # [2,H,N]
        BC = torch.addcmul(bias, BC, weight).to(cd)  # [n,2,H,N]
        xs, trap = xs.to(cd).view(n, H, P), trap.to(cd)
        dt = dt64.to(cd)
        A = -heavy_tail(dd_A.to(cd)).clamp(min=self.A_floor)
        inc = dt64.unsqueeze(-1) * (math.pi * rates.tanh()).unsqueeze(-2)
        carried = state["angle"].double() + state["angle_lo"].double()
        angle, angle_lo = split_angle(wrap_angle(carried + inc), cd)  # [n,H,S]
        cos, sin = angle.cos().unsqueeze(1), angle.sin().unsqueeze(1)
        u1, u2 = BC[..., 0 : 2 * S : 2], BC[..., 1 : 2 * S : 2]
        turned = torch.stack([u1 * cos - u2 * sin, u1 * sin + u2 * cos], -1).flatten(-2)
        Bt, Ct = torch.cat([turned, BC[..., 2 * S :]], -1).unbind(1)
        lam, alpha = torch.sigmoid(trap), (A * dt).exp()
        left = ((1 - lam) * dt * alpha).unsqueeze(-1) * state["prev_x"]  # beta_t x_{t-1}
        h = ssm * alpha[..., None, None]
        h = torch.addcmul(h, left.unsqueeze(-1), state["prev_b"].unsqueeze(-2))
        h = torch.addcmul(h, ((lam * dt).unsqueeze(-1) * xs).unsqueeze(-1), Bt.unsqueeze(-2))
        y = torch.linalg.vecdot(h, Ct.unsqueeze(-2))  # h C~ (a batched matvec is slower)
        y = torch.addcmul(y, xs, self.D.to(cd).unsqueeze(-1)).to(x.dtype)
        new = {"ssm": h, "angle": angle, "prev_b": Bt, "prev_x": xs, "angle_lo": angle_lo}
        return self._out(y, z), new
