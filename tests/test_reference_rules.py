"""Every update rule against a float64 reference written here, directly from its equation.

The references are plain loops over time that share nothing with the kernels (no helper of
``recat_rl.ops`` is imported for them). Both kernel forms -- the chunked scan and a loop of the
step -- are compared with them, outputs and every state entry directly (angles modulo 2 pi), with
nonzero initial states, resets at several positions (step 0, inside a chunk, on both sides of a
chunk boundary, the last step) and lengths that are not multiples of the chunk.

The Mamba-3 reference follows the official module (state-spaces/mamba ``modules/mamba3.py`` and
its SISO step reference): per-token ``A``, the trapezoid, ``pi tanh`` bounded angle rates summed
mod 2 pi, the first ``S = N/4`` channel pairs rotated. ``test_mamba3_layer_is_the_official``
checks the whole layer (in_proj split, heavy-tail ``A``, B/C norms, angles shared by the heads,
``silu(z)`` gate) against the same equations.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from recat_rl.nn import build_mixer
from recat_rl.ops.gated_delta_rule import gated_delta_rule_chunked, gated_delta_rule_step
from recat_rl.ops.gated_delta_rule2 import gated_delta_rule2_chunked, gated_delta_rule2_step
from recat_rl.ops.mamba3 import Mamba3State, mamba3_chunked, mamba3_step
from recat_rl.ops.ssd import ssd_chunked, ssd_step

Bsz, H, P, N, S, K, V = 3, 2, 4, 8, 2, 6, 5
CHUNK = 16
RULES = ["ssd", "mamba3", "gated_deltanet", "gated_deltanet2"]
F64 = torch.float64


# -- references: plain loops, float64, written from the published equations -------------------
def where_reset(reset, t, *states):
    """The states with the rows where ``reset[:, t]`` zeroed (a fresh episode)."""
    if reset is None:
        return states
    return tuple(torch.where(reset[:, t].view(-1, *[1] * (s.dim() - 1)), 0.0, s) for s in states)


def ssd_reference(x, dt, A, B, C, D, state, reset):
    """h_t = exp(dt_t A) h_{t-1} + dt_t x_t B_t^T,  y_t = h_t C_t + D x_t."""
    (h,) = state
    ys = []
    for t in range(x.shape[1]):
        (h,) = where_reset(reset, t, h)
        a = torch.exp(dt[:, t] * A)
        h = a[..., None, None] * h + torch.einsum(
            "bhp,bhn->bhpn", dt[:, t, :, None] * x[:, t], B[:, t]
        )
        ys.append(torch.einsum("bhpn,bhn->bhp", h, C[:, t]) + D[:, None] * x[:, t])
    return torch.stack(ys, 1), (h,)


def rotate_first_pairs(u, phi):
    """Pairs (2i, 2i+1), i < phi.shape[-1], rotated by phi_i; the rest unchanged."""
    out = u.clone()
    for i in range(phi.shape[-1]):
        a, b = u[..., 2 * i], u[..., 2 * i + 1]
        c, s = torch.cos(phi[..., i]), torch.sin(phi[..., i])
        out[..., 2 * i] = a * c - b * s
        out[..., 2 * i + 1] = a * s + b * c
    return out


def mamba3_reference(x, dt, A, B, C, trap, angles, D, state, reset):
    """The official SISO recurrence (see the module docstring)."""
    h, phi, kb, kx = state
    ys = []
    for t in range(x.shape[1]):
        h, phi, kb, kx = where_reset(reset, t, h, phi, kb, kx)
        theta = math.pi * torch.tanh(angles[:, t])
        phi = torch.remainder(phi + dt[:, t, :, None] * theta, 2 * math.pi)
        Bt, Ct = rotate_first_pairs(B[:, t], phi), rotate_first_pairs(C[:, t], phi)
        lam = 1 / (1 + torch.exp(-trap[:, t]))
        alpha = torch.exp(A[:, t] * dt[:, t])
        beta, gamma = (1 - lam) * dt[:, t] * alpha, lam * dt[:, t]
        h = (
            alpha[..., None, None] * h
            + beta[..., None, None] * torch.einsum("bhp,bhn->bhpn", kx, kb)
            + gamma[..., None, None] * torch.einsum("bhp,bhn->bhpn", x[:, t], Bt)
        )
        ys.append(torch.einsum("bhpn,bhn->bhp", h, Ct) + D[:, None] * x[:, t])
        kb, kx = Bt, x[:, t]
    return torch.stack(ys, 1), (h, phi, kb, kx)


def gdn_reference(q, k, v, log_alpha, beta, state, reset):
    """S_t = alpha_t (I - beta_t k_t k_t^T) S_{t-1} + beta_t k_t v_t^T,  o_t = S_t^T q_t / sqrt(K)."""
    (Sm,) = state
    eye = torch.eye(q.shape[-1], dtype=q.dtype)
    os = []
    for t in range(q.shape[1]):
        (Sm,) = where_reset(reset, t, Sm)
        kt, bt = k[:, t], beta[:, t, :, None, None]
        erase = eye - bt * kt[..., :, None] * kt[..., None, :]
        Sm = torch.exp(log_alpha[:, t])[..., None, None] * (erase @ Sm)
        Sm = Sm + bt * kt[..., :, None] * v[:, t, :, None, :]
        os.append((Sm * q[:, t, :, :, None]).sum(-2) / math.sqrt(q.shape[-1]))
    return torch.stack(os, 1), (Sm,)


def gdn2_reference(q, k, v, g, b, w, state, reset):
    """S_t = (I - k_t (b_t*k_t)^T) Diag(exp(g_t)) S_{t-1} + k_t (w_t*v_t)^T,  o_t = S_t^T q_t / sqrt(K)."""
    (Sm,) = state
    eye = torch.eye(q.shape[-1], dtype=q.dtype)
    os = []
    for t in range(q.shape[1]):
        (Sm,) = where_reset(reset, t, Sm)
        kt = k[:, t]
        erase = eye - kt[..., :, None] * (b[:, t] * kt)[..., None, :]
        decay = torch.diag_embed(torch.exp(g[:, t]))
        Sm = erase @ (decay @ Sm) + kt[..., :, None] * (w[:, t] * v[:, t])[..., None, :]
        os.append((Sm * q[:, t, :, :, None]).sum(-2) / math.sqrt(q.shape[-1]))
    return torch.stack(os, 1), (Sm,)


# -- the kernels, in one calling convention ----------------------------------------------------
def make_case(rule, T, seed=0):
    """float64 inputs (``[B, T, ...]`` and per-head constants) and a random initial state."""
    gen = torch.Generator().manual_seed(seed)

    def rn(*shape):
        return torch.randn(*shape, dtype=F64, generator=gen)

    def ru(*shape):
        return torch.rand(*shape, dtype=F64, generator=gen)

    if rule in ("ssd", "mamba3"):
        d = dict(x=rn(Bsz, T, H, P), dt=0.05 + 0.5 * ru(Bsz, T, H), B=rn(Bsz, T, H, N))
        d["C"] = rn(Bsz, T, H, N)
        const = dict(D=rn(H))
        if rule == "ssd":
            const["A"] = -0.1 - ru(H)
            return d, const, (rn(Bsz, H, P, N),)
        d.update(A=-0.1 - ru(Bsz, T, H), trap=rn(Bsz, T, H), angles=2 * rn(Bsz, T, H, S))
        state = (rn(Bsz, H, P, N), 2 * math.pi * ru(Bsz, H, S), rn(Bsz, H, N), rn(Bsz, H, P))
        return d, const, state
    q, k = (F.normalize(rn(Bsz, T, H, K), dim=-1) for _ in "qk")
    d = dict(q=q, k=k, v=rn(Bsz, T, H, V))
    if rule == "gated_deltanet":
        d.update(log_alpha=-ru(Bsz, T, H), beta=ru(Bsz, T, H))
    else:
        d.update(log_decay=-ru(Bsz, T, H, K), erase=ru(Bsz, T, H, K), write=ru(Bsz, T, H, V))
    return d, {}, (rn(Bsz, H, K, V),)


REFERENCE = {
    "ssd": lambda d, c, s, r: ssd_reference(**d, **c, state=s, reset=r),
    "mamba3": lambda d, c, s, r: mamba3_reference(**d, **c, state=s, reset=r),
    "gated_deltanet": lambda d, c, s, r: gdn_reference(*d.values(), state=s, reset=r),
    "gated_deltanet2": lambda d, c, s, r: gdn2_reference(*d.values(), state=s, reset=r),
}


def kernel_state(state):
    """A Mamba3State from the reference's ``(ssm, angle, prev_b, prev_x)`` (the angle with no
    rounding error yet) or from a kernel's own five entries."""
    if len(state) == 4:
        state = (*state, torch.zeros_like(state[1]))
    return Mamba3State(*state)


def compared(rule, states):
    """A kernel's state entries as the reference's: Mamba-3's angle as its pair carries it,
    ``angle + angle_lo``, in float64."""
    if rule != "mamba3":
        return states
    s = Mamba3State(*states)
    return (s.ssm, s.angle64(), s.prev_b, s.prev_x)


REFERENCE_STATE = ("ssm", "angle", "prev_b", "prev_x")


def run_chunked(rule, d, c, state, reset):
    kw = dict(reset=reset, chunk_size=CHUNK)
    if rule == "ssd":
        y, h = ssd_chunked(**d, **c, state=state[0], **kw)
        return y, (h,)
    if rule == "mamba3":
        y, s = mamba3_chunked(**d, **c, state=kernel_state(state), **kw)
        return y, tuple(s)
    kernel = gated_delta_rule_chunked if rule == "gated_deltanet" else gated_delta_rule2_chunked
    o, Sm = kernel(*d.values(), state=state[0], **kw)
    return o, (Sm,)


def run_step(rule, d_t, c, state):
    if rule == "ssd":
        y, h = ssd_step(**d_t, **c, state=state[0])
        return y, (h,)
    if rule == "mamba3":
        y, s = mamba3_step(**d_t, **c, state=kernel_state(state))
        return y, tuple(s)
    kernel = gated_delta_rule_step if rule == "gated_deltanet" else gated_delta_rule2_step
    o, Sm = kernel(*d_t.values(), state[0])
    return o, (Sm,)


def run_step_loop(rule, d, c, state, reset):
    ys = []
    for t in range(next(iter(d.values())).shape[1]):
        state = where_reset(reset, t, *state)
        y, state = run_step(rule, {k: v[:, t] for k, v in d.items()}, c, state)
        ys.append(y)
    return torch.stack(ys, 1), state


def max_rel(a, b):
    """max |a - b| / max |b| over the whole tensor."""
    return float((a.double() - b).abs().max() / b.abs().max().clamp_min(1e-30))


def angle_gap(a, b):
    """max |a - b| modulo 2 pi, relative to 2 pi."""
    d = torch.remainder(a.double() - b + math.pi, 2 * math.pi) - math.pi
    return float(d.abs().max() / (2 * math.pi))


def assert_matches(rule, got, ref, tol, what):
    y, states = got
    y_ref, states_ref = ref
    assert max_rel(y, y_ref) <= tol, (rule, what, "y", max_rel(y, y_ref))
    names = REFERENCE_STATE if rule == "mamba3" else ("state",)
    for name, s, s_ref in zip(names, compared(rule, states), states_ref, strict=True):
        err = angle_gap(s, s_ref) if name == "angle" else max_rel(s, s_ref)
        assert err <= tol, (rule, what, name, err)


def resets(T):
    """Resets at step 0 (row 1), inside a chunk and on both sides of a boundary (row 0), last
    step (row 2); row 2 also has none before it."""
    r = torch.zeros(Bsz, T, dtype=torch.bool)
    r[0, [t for t in (5, CHUNK - 1, CHUNK, 2 * CHUNK + 3) if t < T]] = True
    r[1, 0] = True
    r[2, T - 1] = True
    return r


# -- tests -----------------------------------------------------------------------------------
@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("T", [1, 13, 37, 70])
@pytest.mark.parametrize("with_reset", [False, True])
def test_float64_kernels_equal_the_reference(rule, T, with_reset):
    d, c, state = make_case(rule, T)
    reset = resets(T) if with_reset else None
    ref = REFERENCE[rule](d, c, state, reset)
    assert_matches(rule, run_chunked(rule, d, c, state, reset), ref, 1e-10, "chunked")
    assert_matches(rule, run_step_loop(rule, d, c, state, reset), ref, 1e-10, "step")


@pytest.mark.parametrize("rule", RULES)
def test_float32_kernels_equal_the_reference(rule):
    T = 70
    d, c, state = make_case(rule, T)
    reset = resets(T)
    ref = REFERENCE[rule](d, c, state, reset)
    f32 = (lambda z: {k: v.float() for k, v in z.items()}), (lambda s: tuple(t.float() for t in s))
    d32, c32, s32 = f32[0](d), f32[0](c), f32[1](state)
    chunked = run_chunked(rule, d32, c32, s32, reset)
    looped = run_step_loop(rule, d32, c32, s32, reset)
    for got, what in ((chunked, "chunked"), (looped, "step")):
        assert got[0].dtype == torch.float32 and all(s.dtype == torch.float32 for s in got[1])
        assert_matches(rule, got, ref, 2e-5, what)


def test_mamba3_per_token_decay_and_quarter_pairs_matter():
    """The reference is sensitive to what distinguishes the official rule: per-token ``A`` (a
    per-head mean instead changes the output) and only ``S`` pairs rotating (rotating all N/2
    pairs at the same angles changes it)."""
    d, c, state = make_case("mamba3", 40)
    y = mamba3_reference(**d, **c, state=state, reset=None)[0]
    mean_A = d["A"].mean(1, keepdim=True).expand_as(d["A"])
    y_mean = mamba3_reference(**{**d, "A": mean_A}, **c, state=state, reset=None)[0]
    assert max_rel(y_mean, y) > 1e-2
    all_pairs = torch.cat([d["angles"]] * (N // 2 // S), dim=-1)
    state_all = (state[0], torch.cat([state[1]] * (N // 2 // S), -1), *state[2:])
    y_all = mamba3_reference(**{**d, "angles": all_pairs}, **c, state=state_all, reset=None)[0]
    assert max_rel(y_all, y) > 1e-2


def official_mamba3_layer(m, u, reset):
    """The official Mamba-3 layer (SISO, is_outproj_norm=False) from the mixer's parameters,
    written out: in_proj split, dt / A / B / C / angles, the reference recurrence, silu(z)."""
    H_, P_, N_, S_ = m.n_heads, m.head_dim, m.d_state, m.num_rope_angles
    zxbc = u @ m.in_proj.weight.T
    z, x, B, C, dd_dt, dd_A, trap, ang = torch.split(
        zxbc, [m.d_inner, m.d_inner, N_, N_, H_, H_, H_, S_], dim=-1
    )
    Bb, T = u.shape[:2]
    heavy = torch.where(dd_A >= 0, 1 + dd_A, 1 / (1 - dd_A))
    A = torch.clamp(-heavy, max=-m.A_floor)
    dt = F.softplus(dd_dt + m.dt_bias)

    def rms(t, weight):
        return t * torch.rsqrt(t.pow(2).mean(-1, keepdim=True) + 1e-5) * weight

    Bn = rms(B, m.B_norm.weight)[:, :, None, :] + m.B_bias
    Cn = rms(C, m.C_norm.weight)[:, :, None, :] + m.C_bias
    angles = ang[:, :, None, :].expand(Bb, T, H_, S_)  # shared by the heads
    zeros = (
        torch.zeros(Bb, H_, P_, N_, dtype=F64),
        torch.zeros(Bb, H_, S_, dtype=F64),
        torch.zeros(Bb, H_, N_, dtype=F64),
        torch.zeros(Bb, H_, P_, dtype=F64),
    )
    y, _ = mamba3_reference(
        x.reshape(Bb, T, H_, P_), dt, A, Bn, Cn, trap, angles, m.D, zeros, reset
    )
    return (y.reshape(Bb, T, -1) * F.silu(z)) @ m.out_proj.weight.T


def test_mamba3_layer_is_the_official():
    torch.manual_seed(0)
    m = build_mixer("mamba3", 32, d_state=16, head_dim=8).double()
    assert m.num_rope_angles == 16 // 4  # rope_fraction 0.5: N/4 rotated pairs
    assert m.B_norm.eps == m.C_norm.eps == 1e-5
    with torch.no_grad():  # dd_A of both signs, so both branches of the heavy tail are used
        m.in_proj.weight.mul_(3.0)
    u = torch.randn(2, 30, 32, dtype=F64)
    reset = torch.zeros(2, 30, dtype=torch.bool)
    reset[1, 11] = True
    with torch.no_grad():
        ref = official_mamba3_layer(m, u, reset)
        y, _ = m(u, reset=reset)
        y_step = []
        state = m.init_state(2, dtype=F64)
        for t in range(30):
            state = state.apply(lambda s, t=t: where_reset(reset, t, s)[0])
            y_t, state = m.step(u[:, t], state)
            y_step.append(y_t)
    assert max_rel(y, ref) <= 1e-10
    assert max_rel(torch.stack(y_step, 1), ref) <= 1e-10


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16, torch.float32])
@pytest.mark.parametrize("state_dtype", [torch.bfloat16, torch.float32])
def test_one_dtype_rule(rule, dtype, state_dtype):
    """Chunked and step, whatever the input and state dtypes: every state entry (the Mamba-3
    angle too) float32, the output in the input dtype; the step's bf16 rounding of the angle
    does not accumulate (it is float32 after the first step)."""
    T = 20
    d, c, state = make_case(rule, T)
    d, c = ({k: v.to(dtype) for k, v in z.items()} for z in (d, c))
    state = tuple(s.to(state_dtype) for s in state)
    reset = resets(T)
    for y, states in (
        run_chunked(rule, d, c, state, reset),
        run_step(rule, {k: v[:, 0] for k, v in d.items()}, c, state),
        run_step_loop(rule, d, c, state, reset),
    ):
        assert y.dtype == dtype
        assert all(s.dtype == torch.float32 for s in states)


@pytest.mark.parametrize("rule", RULES)
def test_bf16_input_at_4096_steps(rule):
    """bf16 inputs over 4,096 steps: chunked and step agree to float32 accuracy in the state
    (both accumulate in float32) and to bf16 rounding in the output."""
    T = 4096
    d, c, state = make_case(rule, T)
    d, c = ({k: v.to(torch.bfloat16) for k, v in z.items()} for z in (d, c))
    state = tuple(s.float() for s in state)
    reset = torch.zeros(Bsz, T, dtype=torch.bool)
    reset[:, [1000, 3001]] = True
    y, s = run_chunked(rule, d, c, state, reset)
    y_loop, s_loop = run_step_loop(rule, d, c, state, reset)
    assert max_rel(y.float(), y_loop.float()) <= 1e-2
    names = REFERENCE_STATE if rule == "mamba3" else ("state",)
    for name, a, b in zip(names, compared(rule, s), compared(rule, s_loop), strict=True):
        err = angle_gap(a, b.double()) if name == "angle" else max_rel(a, b.double())
        assert err <= 1e-4, (name, err)


def test_mamba3_float32_angle_does_not_drift_over_4096_steps():
    """The cumulative angle in float32 over 4,096 steps advancing ~0.5 rad each (~40 wraps):
    chunked and step stay within a few float32 roundings of the float64 reference (an unwrapped
    float32 cumsum is ~1e-4 rad off here, a float32 ``2 pi`` in the wrap 1e-5)."""
    T = 4096
    d, c, state = make_case("mamba3", T)
    d, state = {k: v[:1] for k, v in d.items()}, tuple(s[:1] for s in state)
    y_ref, s_ref = mamba3_reference(**d, **c, state=state, reset=None)
    f32 = ({k: v.float() for k, v in d.items()}, {k: v.float() for k, v in c.items()})
    s32 = tuple(s.float() for s in state)
    for what, (y, s) in (
        ("chunked", run_chunked("mamba3", *f32, s32, None)),
        ("step", run_step_loop("mamba3", *f32, s32, None)),
    ):
        assert max_rel(y, y_ref) <= 1e-6, what
        s = compared("mamba3", s)
        assert angle_gap(s[1], s_ref[1]) <= 3e-6, (what, angle_gap(s[1], s_ref[1]))
        assert max_rel(s[0], s_ref[0]) <= 2e-5, what


def mamba3_float32_row(T):
    """One row of the Mamba-3 case over ``T`` steps in float32: inputs, constants, state."""
    d, c, state = make_case("mamba3", T)
    f32 = {k: v[:1].float() for k, v in d.items()}, {k: v.float() for k, v in c.items()}
    return *f32, tuple(s[:1].float() for s in state)


def test_mamba3_chunked_angle_is_one_float32_rounding_at_4096_steps():
    """On float32 inputs the chunked angle is the float64 angle of the same inputs rounded once
    (half an ulp at pi: 1.2e-7 rad): rates, increments and sum are float64. Float32 rates
    (``pi tanh(angles)`` rounded at every step) put it ~1e-6 rad off here, 1e-5 at T=16,384."""
    d, c, s32 = mamba3_float32_row(4096)
    _, s = run_chunked("mamba3", d, c, s32, None)
    as64 = ({k: v.double() for k, v in z.items()} for z in (d, c))
    _, s64 = run_chunked("mamba3", *as64, tuple(x.double() for x in s32), None)
    assert angle_gap(s[1], s64[1]) * 2 * math.pi <= 1.3e-7
    carried = compared("mamba3", s)[1]  # the pair holds the float64 angle itself
    assert angle_gap(carried, s64[1]) * 2 * math.pi <= 1e-12


def test_mamba3_step_carries_the_angle_without_a_rounding_per_step():
    """The step keeps the angle as a float32 pair (``angle``, ``angle_lo``): over 4,096 float32
    steps its carried frame stays with the chunked form's, ``ssm`` and ``prev_b`` to float32
    accumulation (one float32 angle per step made a random walk of roundings: ~5e-6 rad here)."""
    d, c, s32 = mamba3_float32_row(4096)
    _, chunked = run_chunked("mamba3", d, c, s32, None)
    _, looped = run_step_loop("mamba3", d, c, s32, None)
    chunked, looped = Mamba3State(*chunked), Mamba3State(*looped)
    assert angle_gap(chunked.angle64(), looped.angle64()) * 2 * math.pi <= 1e-9
    assert max_rel(looped.ssm, chunked.ssm.double()) <= 2e-6
    assert max_rel(looped.prev_b, chunked.prev_b.double()) <= 2e-6
