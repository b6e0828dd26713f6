"""flash-linear-attention (fla >= 0.5.1) adapters: ``mamba2``, ``gated_deltanet``,
``gated_deltanet2``, with this package's kernel signatures.

NOT RUN here: written against fla's documented API (``chunk_simple_gla``,
``fused_recurrent_simple_gla``, ``chunk_gated_delta_rule``, ``fused_recurrent_gated_delta_rule``,
``chunk_gdn2``, ``fused_recurrent_gdn2``; inputs ``[B, T, H, ...]``, float32 states, ``cu_seqlens``
varlen with batch 1), and selected only on CUDA where fla imports. Layouts: fla's delta-rule
state ``[N, H, K, V]`` is ours; the SSD state ``[B, H, P, N]`` is fla's ``state_v_first``
layout. Resets go in as varlen pieces (:class:`~recat_rl.ops.backends.varlen.Varlen`); non-finite
inputs are handled as by the torch kernels (:class:`~recat_rl.ops.nonfinite.FiniteInputs`).
fla's own chunk sizes are used (``chunk_size`` tunes the torch kernels only).
"""

from __future__ import annotations

import torch

from recat_rl.ops.backends.varlen import Varlen
from recat_rl.ops.decay_scan import heads_of_groups
from recat_rl.ops.nonfinite import FiniteInputs


def _initial(fin: FiniteInputs, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
    if fin.states is None:
        return torch.zeros(shape, dtype=torch.float32, device=like.device)
    return fin.states[0].float().contiguous()


def _packed(kernel, inputs, h0, reset, **kw):
    """``kernel(*inputs, initial_state=h0, output_final_state=True, **kw)``, the rows cut at
    their resets into varlen pieces."""
    if reset is None:
        return kernel(*inputs, initial_state=h0, output_final_state=True, **kw)
    vl = Varlen(reset)
    o, ht = kernel(
        *(vl.pack(t) for t in inputs),
        initial_state=vl.initial(h0),
        output_final_state=True,
        cu_seqlens=vl.cu_seqlens,
        **kw,
    )
    return vl.unpack(o), vl.final(ht)


def mamba2_chunked(x, dt, A, B, C, *, D=None, state=None, reset=None, chunk_size=None):
    """:func:`recat_rl.ops.ssd.ssd_chunked` on ``chunk_simple_gla`` (q=C, k=B, v=dt x, g=dt A)."""
    from fla.ops.simple_gla import chunk_simple_gla

    B, C = heads_of_groups(B, x.shape[2]), heads_of_groups(C, x.shape[2])
    fin = FiniteInputs((x, dt, B, C), None if state is None else (state,), reset)
    x_, dt_, B_, C_ = fin.inputs
    Bsz, _, H, P = x.shape
    h0 = _initial(fin, (Bsz, H, P, B.shape[-1]), x)
    g = (dt_.float() * A.float()).contiguous()
    o, ht = _packed(
        chunk_simple_gla, (C_, B_, x_ * dt_[..., None], g), h0, reset, scale=1.0, state_v_first=True
    )
    y = o if D is None else o + x_ * D[:, None].to(o.dtype)
    y, h = fin.finish(y, ht)
    return y.to(x.dtype), h.float()


def mamba2_step(x, dt, A, B, C, state, *, D=None):
    """:func:`recat_rl.ops.ssd.ssd_step` on ``fused_recurrent_simple_gla`` (one step)."""
    from fla.ops.simple_gla import fused_recurrent_simple_gla

    B, C = heads_of_groups(B, x.shape[1]), heads_of_groups(C, x.shape[1])
    g = (dt.float() * A.float())[:, None]
    o, ht = fused_recurrent_simple_gla(
        C[:, None], B[:, None], (x * dt[..., None])[:, None], g=g, scale=1.0,
        initial_state=state.float().contiguous(), output_final_state=True, state_v_first=True,
    )  # fmt: skip
    y = o[:, 0] if D is None else o[:, 0] + x * D[:, None].to(o.dtype)
    return y.to(x.dtype), ht.float()


def gated_deltanet_chunked(
    q, k, v, log_alpha, beta, *, state=None, reset=None, chunk_size=None, scale=None
):
    """:func:`recat_rl.ops.gated_delta_rule.gated_delta_rule_chunked` on ``chunk_gated_delta_rule``."""
    from fla.ops.gated_delta_rule import chunk_gated_delta_rule

    fin = FiniteInputs((q, k, v, log_alpha, beta), None if state is None else (state,), reset)
    Bsz, _, H, K = q.shape
    h0 = _initial(fin, (Bsz, H, K, v.shape[-1]), q)
    scale = K**-0.5 if scale is None else scale
    q_, k_, v_, g, b = fin.inputs
    o, ht = _packed(chunk_gated_delta_rule, (q_, k_, v_, g.float(), b), h0, reset, scale=scale)
    o, S = fin.finish(o, ht)
    return o.to(q.dtype), S.float()


def gated_deltanet_step(q, k, v, log_alpha, beta, state, *, scale=None):
    """:func:`recat_rl.ops.gated_delta_rule.gated_delta_rule_step` on
    ``fused_recurrent_gated_delta_rule`` (one step)."""
    from fla.ops.gated_delta_rule import fused_recurrent_gated_delta_rule

    scale = q.shape[-1] ** -0.5 if scale is None else scale
    o, ht = fused_recurrent_gated_delta_rule(
        q[:, None], k[:, None], v[:, None], g=log_alpha.float()[:, None], beta=beta[:, None],
        scale=scale, initial_state=state.float().contiguous(), output_final_state=True,
    )  # fmt: skip
    return o[:, 0].to(q.dtype), ht.float()


def gated_deltanet2_chunked(
    q, k, v, log_decay, erase, write, *, state=None, reset=None, chunk_size=None, scale=None
):
    """:func:`recat_rl.ops.gated_delta_rule2.gated_delta_rule2_chunked` on ``chunk_gdn2``."""
    from fla.ops.gdn2 import chunk_gdn2

    inputs = (q, k, v, log_decay, erase, write)
    fin = FiniteInputs(inputs, None if state is None else (state,), reset)
    Bsz, _, H, K = q.shape
    h0 = _initial(fin, (Bsz, H, K, v.shape[-1]), q)
    scale = K**-0.5 if scale is None else scale
    q_, k_, v_, g, b, w = fin.inputs
    o, ht = _packed(chunk_gdn2, (q_, k_, v_, g.float(), b, w), h0, reset, scale=scale)
    o, S = fin.finish(o, ht)
    return o.to(q.dtype), S.float()


def gated_deltanet2_step(q, k, v, log_decay, erase, write, state, *, scale=None):
    """:func:`recat_rl.ops.gated_delta_rule2.gated_delta_rule2_step` on ``fused_recurrent_gdn2``."""
    from fla.ops.gdn2 import fused_recurrent_gdn2

    scale = q.shape[-1] ** -0.5 if scale is None else scale
    o, ht = fused_recurrent_gdn2(
        q[:, None], k[:, None], v[:, None], log_decay.float()[:, None], erase[:, None],
        write[:, None], scale=scale, initial_state=state.float().contiguous(),
        output_final_state=True,
    )  # fmt: skip
    return o[:, 0].to(q.dtype), ht.float()
