"""state-spaces/mamba (mamba-ssm >= 2.3.2) adapters: ``mamba2`` and ``mamba3``, with this
package's kernel signatures.

NOT RUN here: written against mamba_ssm's documented API and selected only on CUDA where it
imports. ``mamba2``: ``mamba_chunk_scan_combined`` (per-head ``B, C`` as ``ngroups = H``; resets
as ``seq_idx``, whose episode 0 owns the initial state exactly as our ``segment_ids``) and
``selective_state_update`` (per-head scalars broadcast over ``P``, as its Mamba-2 module does).
``mamba3``: ``mamba3_siso_combined`` (resets as ``cu_seqlens`` varlen pieces, batch 1) and
``mamba3_siso_step``; their inputs are ours (pre-activation ``trap`` and ``angles``, ``A dt``
and ``dt`` as ``[B, H, T]``), ``B, C`` come with their bias added so the kernels' biases are
zero, and the states ``(angle, ssm, k, v)`` are our :class:`~recat_rl.ops.mamba3.Mamba3State`
fields in the same layouts (the kernels take the float32 ``angle`` and carry no rounding error:
``angle_lo`` goes in unused and comes back zero). The Mamba-3 kernel computes ``Q, K, V`` in
bf16 whatever their dtype. States are returned in float32.
"""

from __future__ import annotations

import inspect

import torch

from recat_rl.ops._checks import segment_ids
from recat_rl.ops.backends.varlen import Varlen
from recat_rl.ops.decay_scan import heads_of_groups
from recat_rl.ops.mamba3 import Mamba3State
from recat_rl.ops.nonfinite import FiniteInputs, zero_bad

CHUNK_SIZE = 64
"""steps per chunk when the caller leaves ``chunk_size=None`` (the torch kernels' default differs)"""


def mamba2_chunked(x, dt, A, B, C, *, D=None, state=None, reset=None, chunk_size=None):
    """:func:`recat_rl.ops.ssd.ssd_chunked` on ``mamba_chunk_scan_combined``."""
    from mamba_ssm.ops.triton.ssd_combined import mamba_chunk_scan_combined

    B, C = heads_of_groups(B, x.shape[2]), heads_of_groups(C, x.shape[2])
    fin = FiniteInputs((x, dt, B, C), None if state is None else (state,), reset)
    x_, dt_, B_, C_ = fin.inputs
    kw = {}
    if "state_dtype" in inspect.signature(mamba_chunk_scan_combined).parameters:
        kw["state_dtype"] = torch.float32
    else:  # older releases return the final state in C's dtype
        B_, C_ = B_.float(), C_.float()
    seq_idx = None
    if reset is not None:
        seq_idx = segment_ids(reset, *reset.shape, reset.device).to(torch.int32)
    h0 = None if fin.states is None else fin.states[0].float()
    y, h = mamba_chunk_scan_combined(
        x_, dt_, A.float(), B_, C_, chunk_size or CHUNK_SIZE, D=D, initial_states=h0, seq_idx=seq_idx,
        return_final_states=True, **kw,
    )  # fmt: skip
    y, h = fin.finish(y, h)
    return y.to(x.dtype), h.float()


def mamba2_step(x, dt, A, B, C, state, *, D=None):
    """:func:`recat_rl.ops.ssd.ssd_step` on ``selective_state_update`` (on a copy of the state)."""
    from mamba_ssm.ops.triton.selective_state_update import selective_state_update

    H, P, N = state.shape[1:]
    B, C = heads_of_groups(B, H), heads_of_groups(C, H)
    new = state.float().clone()
    y = selective_state_update(
        new, x, dt[..., None].expand(-1, H, P), A.float()[:, None, None].expand(H, P, N), B, C,
        D=None if D is None else D[:, None].expand(H, P),
    )  # fmt: skip
    return y.to(x.dtype), new


def _heads_last(t: torch.Tensor) -> torch.Tensor:
    """``[B, T, H] -> [B, H, T]`` (the Mamba-3 kernels' layout of per-head scalars)."""
    return t.transpose(1, 2).contiguous()


def mamba3_chunked(
    x, dt, A, B, C, trap, angles, *, D=None, state=None, reset=None, chunk_size=None
):
    """:func:`recat_rl.ops.mamba3.mamba3_chunked` on ``mamba3_siso_combined``."""
    from mamba_ssm.ops.triton.mamba3.mamba3_siso_combined import mamba3_siso_combined

    Bsz, _, H, P = x.shape
    N, S = B.shape[-1], angles.shape[-1]
    gates = (torch.sigmoid(trap.float()), torch.tanh(angles.float()))  # +-inf saturate: valid
    fin = FiniteInputs((x, dt, A, B, C, *gates), state, reset)
    x_, dt_, A_, B_, C_ = fin.inputs[:5]
    trap_, angles_ = zero_bad(trap, fin.bad), zero_bad(angles, fin.bad)
    s0 = fin.states or Mamba3State.zeros(Bsz, H, P, N, S, dtype=torch.float32, device=x.device)
    s0 = (s0[1], s0[0], s0[2], s0[3])  # the kernel's order: angle, ssm, k, v
    zero_bias = torch.zeros(H, N, dtype=torch.float32, device=x.device)
    seq = dict(Q=C_, K=B_, V=x_, Angles=angles_.float())
    per_head = dict(ADT=(A_ * dt_).float(), DT=dt_.float(), Trap=trap_)
    kw = dict(Q_bias=zero_bias, K_bias=zero_bias, D=D, Z=None, chunk_size=chunk_size or CHUNK_SIZE)
    if reset is None:
        out = mamba3_siso_combined(
            **seq, **{k: _heads_last(v) for k, v in per_head.items()}, **kw,
            Input_States=s0, return_final_states=True,
        )  # fmt: skip
        y, *final = out
    else:
        vl = Varlen(reset)
        out = mamba3_siso_combined(
            **{k: vl.pack(v) for k, v in seq.items()},
            **{k: _heads_last(vl.pack(v)) for k, v in per_head.items()}, **kw,
            Input_States=tuple(vl.initial(s) for s in s0), return_final_states=True,
            cu_seqlens=vl.cu_seqlens.to(torch.int32),
        )  # fmt: skip
        y, *final = out
        y, final = vl.unpack(y), [vl.final(s) for s in final]
    angle, ssm, k, v = (s.float() for s in final)
    y, *new = fin.finish(y, ssm, angle, k, v, torch.zeros_like(angle))
    return y.to(x.dtype), Mamba3State(*new)


def mamba3_step(x, dt, A, B, C, trap, angles, state, *, D=None):
    """:func:`recat_rl.ops.mamba3.mamba3_step` on ``mamba3_siso_step``."""
    from mamba_ssm.ops.triton.mamba3.mamba3_siso_step import mamba3_siso_step

    H, N = B.shape[1:]
    zero_bias = torch.zeros(H, N, dtype=torch.float32, device=x.device)
    y, (angle, ssm, k, v) = mamba3_siso_step(
        C, B, x, (A * dt).float(), dt.float(), trap, zero_bias, zero_bias, angles.float(), D=D, Z=None,
        Input_States=(state.angle.float(), state.ssm.float(), state.prev_b, state.prev_x),
    )  # fmt: skip
    angle = angle.float()
    return y.to(x.dtype), Mamba3State(ssm.float(), angle, k.float(), v.float(), 0 * angle)
