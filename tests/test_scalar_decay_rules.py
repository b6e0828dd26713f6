"""Kernel-level tests of the scalar-decay rules: SSD (Mamba-2) and Mamba-3."""

from __future__ import annotations

import pytest
import torch

from conftest import rel_rms, step_loop
from recat_rl.ops.decay_scan import decay_scan_chunked, decay_scan_step
from recat_rl.ops.mamba3 import Mamba3State, mamba3_chunked, mamba3_step
from recat_rl.ops.ssd import ssd_chunked, ssd_step

B, H, P, N, S = 3, 2, 4, 8, 2


def ssd_inputs(T, dtype, batch=B):
    return dict(
        x=torch.randn(batch, T, H, P, dtype=dtype),
        dt=torch.rand(batch, T, H, dtype=dtype) * 0.5,
        A=-torch.rand(H, dtype=dtype) - 0.1,
        B=torch.randn(batch, T, H, N, dtype=dtype),
        C=torch.randn(batch, T, H, N, dtype=dtype),
        D=torch.randn(H, dtype=dtype),
    )


def mamba3_inputs(T, dtype, batch=B):
    d = ssd_inputs(T, dtype, batch)
    d["A"] = -torch.rand(batch, T, H, dtype=dtype) - 0.1  # per token
    d["trap"] = torch.randn(batch, T, H, dtype=dtype)
    d["angles"] = torch.randn(batch, T, H, S, dtype=dtype)
    return d


def kernel_loop(step_kernel, d, state, reset):
    """Loop ``step_kernel`` over time; ``D`` (and SSD's ``A``) have no time axis."""
    fixed = {k: v for k, v in d.items() if k == "D" or (k == "A" and v.dim() == 1)}
    timed = {k: v for k, v in d.items() if k not in fixed}

    def step(x_t, s):
        return step_kernel(**x_t, **fixed, state=s)

    return step_loop(step, timed, state, reset)


def random_mamba3_state(dtype, batch=B):
    z = Mamba3State.zeros(batch, H, P, N, S, dtype=dtype)
    return Mamba3State(*(torch.randn_like(t) for t in z))


def angle_gap(a, b):
    """Largest difference of two angles modulo 2 pi (both wrapped, so a 2 pi jump is no error)."""
    return float((torch.remainder(a - b + torch.pi, 2 * torch.pi) - torch.pi).abs().max())


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 2e-3)])
@pytest.mark.parametrize("T", [1, 7, 63, 64, 65, 300])
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("with_reset", [False, True])
def test_chunked_equals_step_loop(dtype, tol, T, batch, with_reset):
    reset = (torch.rand(batch, T) < 0.05) if with_reset else None
    d = ssd_inputs(T, dtype, batch)
    s0 = torch.randn(batch, H, P, N, dtype=dtype)
    y, h = ssd_chunked(**d, state=s0, reset=reset)
    y_loop, h_loop = kernel_loop(ssd_step, d, s0, reset)
    assert rel_rms(y, y_loop) <= tol and rel_rms(h, h_loop) <= tol

    d = mamba3_inputs(T, dtype, batch)
    s0 = random_mamba3_state(dtype, batch)
    y, s = mamba3_chunked(**d, state=s0, reset=reset)
    y_loop, s_loop = kernel_loop(mamba3_step, d, s0, reset)
    assert rel_rms(y, y_loop) <= tol
    assert all(a.dtype == b.dtype == dtype for a, b in zip(s, s_loop, strict=True))
    for name in ("ssm", "prev_b", "prev_x"):
        assert rel_rms(getattr(s, name), getattr(s_loop, name)) <= tol, name
    assert angle_gap(s.angle, s_loop.angle) <= tol


@pytest.mark.parametrize("rule", ["ssd", "mamba3"])
def test_reset_equals_fresh_start(rule):
    T, t0 = 50, 17
    reset = torch.zeros(B, T, dtype=torch.bool)
    reset[:, t0] = True
    if rule == "ssd":
        d, s0, f = (
            ssd_inputs(T, torch.float64),
            torch.randn(B, H, P, N, dtype=torch.float64),
            ssd_chunked,
        )
    else:
        d, s0, f = (
            mamba3_inputs(T, torch.float64),
            random_mamba3_state(torch.float64),
            mamba3_chunked,
        )
    y, _ = f(**d, state=s0, reset=reset)
    tail = {k: (v if k == "D" or v.dim() == 1 else v[:, t0:]) for k, v in d.items()}
    y_fresh, _ = f(**tail)
    torch.testing.assert_close(y[:, t0:], y_fresh)
    assert not torch.allclose(y[:, t0:], f(**d, state=s0)[0][:, t0:])  # the reset mattered


def test_gradcheck_chunked_kernels():
    T, b = 6, 2
    reset = torch.zeros(b, T, dtype=torch.bool)
    reset[1, 3] = True
    d = {k: v.requires_grad_() for k, v in ssd_inputs(T, torch.float64, b).items()}
    s0 = torch.randn(b, H, P, N, dtype=torch.float64, requires_grad=True)

    def f_ssd(x, dt, A, B_, C, D, s):
        return ssd_chunked(x, dt, A, B_, C, D=D, state=s, reset=reset, chunk_size=4)

    assert torch.autograd.gradcheck(f_ssd, (*d.values(), s0))

    d = {k: v.requires_grad_() for k, v in mamba3_inputs(T, torch.float64, b).items()}
    s0 = tuple(t.requires_grad_() for t in random_mamba3_state(torch.float64, b))

    def f_m3(x, dt, A, B_, C, D, trap, angles, *s):
        y, st = mamba3_chunked(
            x, dt, A, B_, C, trap, angles, D=D, state=Mamba3State(*s), reset=reset, chunk_size=4
        )
        return y, st.ssm

    assert torch.autograd.gradcheck(f_m3, (*d.values(), *s0))


def test_long_sequence_finite_with_gradients():
    T = 4096
    d = {k: v.requires_grad_() for k, v in ssd_inputs(T, torch.float32, 1).items()}
    reset = torch.rand(1, T) < 0.01
    y, h = ssd_chunked(**d, reset=reset)
    y.square().mean().backward()
    assert torch.isfinite(y).all() and torch.isfinite(h).all()
    assert all(torch.isfinite(v.grad).all() for v in d.values())


def test_bad_input_names_the_argument():
    d = ssd_inputs(5, torch.float32)
    with pytest.raises(ValueError, match="dt"):
        ssd_chunked(**{**d, "dt": d["dt"][:, :4]})
    with pytest.raises(ValueError, match="reset: expected dtype torch.bool"):
        ssd_chunked(**d, reset=torch.zeros(B, 5))
    with pytest.raises(ValueError, match=r"reset: expected shape \[B=3, T=5\]"):
        ssd_chunked(**d, reset=torch.zeros(B, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="state"):
        ssd_chunked(**d, state=torch.zeros(B, H, P, N + 1))
    with pytest.raises(ValueError, match="x"):
        ssd_chunked(**{**d, "x": d["x"][0]})
    q = torch.randn(2, 5, H, N)
    with pytest.raises(ValueError, match="log_a"):
        decay_scan_chunked(q, q, torch.randn(2, 5, H, P), torch.zeros(2, 5))
    with pytest.raises(ValueError, match="state"):
        decay_scan_step(
            q[:, 0], q[:, 0], torch.randn(2, H, P), torch.zeros(2, H), torch.zeros(2, H, P)
        )
    m = mamba3_inputs(5, torch.float32)
    with pytest.raises(ValueError, match=r"angles: expected 1 <= S <= N/2"):
        mamba3_chunked(**{**m, "angles": torch.zeros(B, 5, H, N // 2 + 1)})
    with pytest.raises(ValueError, match="A"):
        mamba3_chunked(**{**m, "A": m["A"][0, 0]})  # per token, not per head
    with pytest.raises(ValueError, match="state: expected a Mamba3State"):
        mamba3_chunked(**m, state=torch.zeros(B, H, P, N))


@pytest.mark.parametrize("groups,heads", [(1, 4), (2, 6), (3, 3)])
@pytest.mark.parametrize("with_reset", [False, True])
def test_grouped_b_c_equal_the_same_b_c_repeated_per_head(groups, heads, with_reset):
    """SSD with ``B, C [.., G, N]`` (a group's heads share them, as Mamba-2's ``n_groups``):
    chunked and step, outputs, final state and gradients, equal to the per-head call with each
    group's ``B, C`` repeated for its heads (``repeat_interleave``)."""
    gen = torch.Generator().manual_seed(groups * 10 + heads)
    T, dt64 = 70, torch.float64

    def rand(*shape):
        return torch.randn(*shape, dtype=dt64, generator=gen)

    x, dt = rand(2, T, heads, P), torch.rand(2, T, heads, dtype=dt64, generator=gen) * 0.5
    A, D, state = (
        -torch.rand(heads, dtype=dt64, generator=gen) - 0.1,
        rand(heads),
        rand(2, heads, P, N),
    )
    Bg, Cg = rand(2, T, groups, N).requires_grad_(), rand(2, T, groups, N).requires_grad_()
    reset = (torch.rand(2, T, generator=gen) < 0.08) if with_reset else None
    rep = heads // groups
    Bh, Ch = (t.repeat_interleave(rep, dim=-2) for t in (Bg, Cg))
    y_g, h_g = ssd_chunked(x, dt, A, Bg, Cg, D=D, state=state, reset=reset)
    y_h, h_h = ssd_chunked(x, dt, A, Bh, Ch, D=D, state=state, reset=reset)
    assert rel_rms(y_g, y_h) <= 1e-12 and rel_rms(h_g, h_h) <= 1e-12
    grads_g = torch.autograd.grad(y_g.square().sum() + h_g.sum(), (Bg, Cg))
    grads_h = torch.autograd.grad(y_h.square().sum() + h_h.sum(), (Bg, Cg))
    for g, e in zip(grads_g, grads_h, strict=True):
        assert rel_rms(g, e) <= 1e-12
    y1, s1 = ssd_step(x[:, 0], dt[:, 0], A, Bg[:, 0], Cg[:, 0], state, D=D)
    y2, s2 = ssd_step(x[:, 0], dt[:, 0], A, Bh[:, 0], Ch[:, 0], state, D=D)
    assert rel_rms(y1, y2) <= 1e-12 and rel_rms(s1, s2) <= 1e-12


def test_groups_must_divide_the_heads():
    x, dt = torch.randn(1, 5, 4, P), torch.rand(1, 5, 4)
    B_ = torch.randn(1, 5, 3, N)
    with pytest.raises(ValueError, match="G dividing the heads H=4"):
        ssd_chunked(x, dt, -torch.rand(4), B_, B_)
    with pytest.raises(ValueError, match="G dividing the heads H=4"):
        ssd_step(x[:, 0], dt[:, 0], -torch.rand(4), B_[:, 0], B_[:, 0], torch.zeros(1, 4, P, N))
    with pytest.raises(ValueError, match="k: expected shape"):
        ssd_chunked(x, dt, -torch.rand(4), torch.randn(1, 5, 2, N), torch.randn(1, 5, 1, N))
