"""Gated DeltaNet and Gated DeltaNet-2: kernels (chunked vs step, resets, gradients, reduction of
GDN-2 to GDN, argument checks) and mixers (chunked vs step, resets, long sequences, bad input)."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from recat_rl.nn.mixers.gated_deltanet import GatedDeltaNet
from recat_rl.nn.mixers.gated_deltanet2 import GatedDeltaNet2
from recat_rl.ops import gated_delta_rule2 as gdn2_ops
from recat_rl.ops.gated_delta_rule import gated_delta_rule_chunked, gated_delta_rule_step
from recat_rl.ops.gated_delta_rule2 import gated_delta_rule2_chunked, gated_delta_rule2_step

H, K, V = 2, 8, 6
TOL = {torch.float64: 1e-6, torch.float32: 2e-3}
TS = [1, 7, 63, 64, 65, 300]
KERNELS = {
    "gdn": (gated_delta_rule_chunked, gated_delta_rule_step),
    "gdn2": (gated_delta_rule2_chunked, gated_delta_rule2_step),
}
MIXERS = [GatedDeltaNet, GatedDeltaNet2]


def rel_rms(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).pow(2).mean().sqrt() / b.pow(2).mean().sqrt().clamp_min(1e-30)).item()


def gates(rule: str, B: int, T: int, dtype, gen) -> tuple[torch.Tensor, ...]:
    """Random gates of ``rule``: (log_alpha, beta) or (log_decay, erase, write)."""

    def rand(*shape):
        return torch.rand(*shape, dtype=dtype, generator=gen)

    if rule == "gdn":
        return -rand(B, T, H), rand(B, T, H)
    return -rand(B, T, H, K), rand(B, T, H, K), rand(B, T, H, V)


def inputs(rule: str, B: int, T: int, dtype, seed: int = 0) -> tuple[tuple[torch.Tensor, ...], ...]:
    gen = torch.Generator().manual_seed(seed)
    q, k = (F.normalize(torch.randn(B, T, H, K, dtype=dtype, generator=gen), dim=-1) for _ in "qk")
    v = torch.randn(B, T, H, V, dtype=dtype, generator=gen)
    state = torch.randn(B, H, K, V, dtype=dtype, generator=gen)
    return (q, k, v, *gates(rule, B, T, dtype, gen)), state


def random_reset(B: int, T: int, seed: int = 1) -> torch.Tensor:
    return torch.rand(B, T, generator=torch.Generator().manual_seed(seed)) < 0.08


def kernel_loop(step, args, state, reset):
    """Python loop of the step kernel; the state is zeroed where ``reset``."""
    outs = []
    for t in range(args[0].shape[1]):
        if reset is not None:
            state = state.masked_fill(reset[:, t, None, None, None], 0.0)
        o, state = step(*(a[:, t] for a in args), state)
        outs.append(o)
    return torch.stack(outs, 1), state


# -- kernels -----------------------------------------------------------------------------------
@pytest.mark.parametrize("rule", list(KERNELS))
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("T", TS)
@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize("with_reset", [False, True])
def test_kernel_chunked_equals_step_loop(rule, dtype, T, B, with_reset):
    chunked, step = KERNELS[rule]
    args, state = inputs(rule, B, T, dtype)
    reset = random_reset(B, T) if with_reset else None
    o, s = chunked(*args, state=state, reset=reset)
    o_ref, s_ref = kernel_loop(step, args, state, reset)
    assert o.dtype == dtype and s.dtype == dtype
    assert rel_rms(o, o_ref) <= TOL[dtype]
    assert rel_rms(s, s_ref) <= TOL[dtype]


@pytest.mark.parametrize("rule", list(KERNELS))
@pytest.mark.parametrize("t0", [37, 64])
def test_kernel_reset_equals_fresh_state(rule, t0):
    chunked, _ = KERNELS[rule]
    T = 150
    args, state = inputs(rule, 2, T, torch.float64)
    reset = torch.zeros(2, T, dtype=torch.bool)
    reset[:, t0] = True
    o, s = chunked(*args, state=state, reset=reset, chunk_size=32)
    o_fresh, s_fresh = chunked(*(a[:, t0:] for a in args), chunk_size=32)
    assert rel_rms(o[:, t0:], o_fresh) <= 1e-12
    assert rel_rms(s, s_fresh) <= 1e-12
    assert rel_rms(o[:, :t0], chunked(*(a[:, :t0] for a in args), state=state)[0]) <= 1e-12


@pytest.mark.parametrize("rule", list(KERNELS))
def test_kernel_gradcheck(rule):
    """Two chunks of 16 (the GDN-2 row blocks of 8 below the diagonal too), padding, resets."""
    chunked, _ = KERNELS[rule]
    args, state = inputs(rule, 1, 20, torch.float64, seed=3)
    args = [a.clone().requires_grad_() for a in (*args, state)]
    reset = torch.zeros(1, 20, dtype=torch.bool)
    reset[0, [5, 17]] = True

    def f(*xs):
        return chunked(*xs[:-1], state=xs[-1], reset=reset, chunk_size=16)

    assert torch.autograd.gradcheck(f, args, fast_mode=True)


@pytest.mark.parametrize("rule", list(KERNELS))
def test_kernel_gradients_finite_with_strong_decay(rule):
    chunked, _ = KERNELS[rule]
    T = 200
    args, state = inputs(rule, 2, T, torch.float32)
    strong = args[3] * 60.0  # decays down to exp(-60) per step: far below float32's range per chunk
    args = [a.requires_grad_() for a in (*args[:3], strong, *args[4:], state)]
    o, s = chunked(*args[:-1], state=args[-1], reset=random_reset(2, T))
    (o.square().sum() + s.square().sum()).backward()
    assert torch.isfinite(o).all() and torch.isfinite(s).all()
    for a in args:
        assert torch.isfinite(a.grad).all()


# -- Gated DeltaNet-2's decayed scores: the factored and the blocked form -----------------------
def scores_by_definition(x, k, G, pair):
    """``sum_c x_tc k_jc exp(G_tc - G_jc)`` over every pair, zero where ``pair`` is false."""
    E = torch.exp(G.unsqueeze(-2) - G.unsqueeze(-3)).masked_fill(~pair.unsqueeze(-1), 0.0)
    return (x.unsqueeze(-2) * k.unsqueeze(-3) * E).sum(-1)


@pytest.fixture(params=["factored", "blocked"])
def scores_form(request, monkeypatch):
    """Run a test with either form of ``decayed_scores`` (the factored one when ``|G| <= 80``)."""
    if request.param == "blocked":
        monkeypatch.setattr(gdn2_ops, "FACTORED_RANGE", -1.0)
    else:
        monkeypatch.setattr(gdn2_ops, "FACTORED_RANGE", float("inf"))
    return request.param


@pytest.mark.parametrize("C", [1, 8, 13, 32])
def test_decayed_scores_equal_the_definition(scores_form, C):
    gen = torch.Generator().manual_seed(C)
    shape = (2, 3, C, K)
    x1, x2, k = (torch.randn(*shape, dtype=torch.float64, generator=gen) for _ in range(3))
    G = (-2 * torch.rand(*shape, dtype=torch.float64, generator=gen)).cumsum(-2)
    episode = (torch.rand(2, 1, C, generator=gen) < 0.2).cumsum(-1)
    pair = (episode.unsqueeze(-1) == episode.unsqueeze(-2)) & torch.ones(C, C).tril().bool()
    for x, out in zip((x1, x2), gdn2_ops.decayed_scores((x1, x2), k, G, pair), strict=True):
        assert rel_rms(out, scores_by_definition(x, k, G, pair)) <= 1e-12


def test_decayed_scores_choose_the_factored_form_only_within_its_range(monkeypatch):
    """Decays stronger than FACTORED_RANGE per chunk take the blocked form (whose exponents are
    all differences): in float32 the scores still equal the definition and stay finite."""
    seen = []
    blocked_diag = gdn2_ops.masked_exp  # called only by the blocked form

    def spy(*a):
        seen.append("blocked")
        return blocked_diag(*a)

    monkeypatch.setattr(gdn2_ops, "masked_exp", spy)
    C = 32
    x, k = torch.randn(2, C, K), torch.randn(2, C, K)
    pair = torch.ones(C, C).tril().bool()
    for per_step, form in ((1.0, "factored"), (4.0, "blocked")):  # 32 or 128 over the chunk
        seen.clear()
        G = torch.full((2, C, K), -per_step).cumsum(-2)
        (out,) = gdn2_ops.decayed_scores((x,), k, G, pair)
        assert ("blocked" in seen) == (form == "blocked")
        ref = scores_by_definition(x.double(), k.double(), G.double(), pair)
        assert torch.isfinite(out).all() and rel_rms(out.double(), ref) <= 1e-5


@pytest.mark.parametrize("with_reset", [False, True])
def test_gdn2_either_scores_form_equals_step_loop(scores_form, with_reset):
    chunked, step = KERNELS["gdn2"]
    args, state = inputs("gdn2", 2, 70, torch.float64)
    reset = random_reset(2, 70) if with_reset else None
    o, s = chunked(*args, state=state, reset=reset, chunk_size=32)
    o_ref, s_ref = kernel_loop(step, args, state, reset)
    assert rel_rms(o, o_ref) <= 1e-10 and rel_rms(s, s_ref) <= 1e-10


def test_gdn2_gradcheck_either_scores_form(scores_form):
    chunked, _ = KERNELS["gdn2"]
    args, state = inputs("gdn2", 1, 20, torch.float64, seed=4)
    args = [a.clone().requires_grad_() for a in (*args, state)]
    reset = torch.zeros(1, 20, dtype=torch.bool)
    reset[0, 11] = True

    def f(*xs):
        return chunked(*xs[:-1], state=xs[-1], reset=reset, chunk_size=16)

    assert torch.autograd.gradcheck(f, args, fast_mode=True)


@pytest.mark.parametrize("T", [1, 65, 130])
def test_gdn2_with_tied_gates_equals_gdn(T):
    B = 3
    (q, k, v, log_alpha, beta), state = inputs("gdn", B, T, torch.float64)
    reset = random_reset(B, T)
    tied = (log_alpha[..., None].expand(-1, -1, -1, K), beta[..., None].expand(-1, -1, -1, K))
    write = beta[..., None].expand(-1, -1, -1, V)
    o1, s1 = gated_delta_rule_chunked(q, k, v, log_alpha, beta, state=state, reset=reset)
    o2, s2 = gated_delta_rule2_chunked(q, k, v, *tied, write, state=state, reset=reset)
    assert rel_rms(o2, o1) <= 1e-12 and rel_rms(s2, s1) <= 1e-12
    o1, s1 = gated_delta_rule_step(q[:, 0], k[:, 0], v[:, 0], log_alpha[:, 0], beta[:, 0], state)
    step2 = (z[:, 0] for z in (q, k, v, *tied, write))
    o2, s2 = gated_delta_rule2_step(*step2, state)
    assert rel_rms(o2, o1) <= 1e-12 and rel_rms(s2, s1) <= 1e-12


@pytest.mark.parametrize("rule", list(KERNELS))
def test_kernel_low_precision_input_accumulates_in_float32(rule):
    chunked, _ = KERNELS[rule]
    args, state = inputs(rule, 2, 70, torch.float32)
    o32, _ = chunked(*args, state=state)
    o16, s16 = chunked(*(a.bfloat16() for a in args), state=state)
    assert o16.dtype == torch.bfloat16 and s16.dtype == torch.float32
    assert rel_rms(o16.float(), o32) < 5e-2


def _bad_kernel_inputs(rule):
    args, state = inputs(rule, 2, 5, torch.float32)
    names = [
        "q",
        "k",
        "v",
        *(["log_alpha", "beta"] if rule == "gdn" else ["log_decay", "erase", "write"]),
    ]
    return dict(zip(names, args, strict=True)), state


@pytest.mark.parametrize("rule", list(KERNELS))
@pytest.mark.parametrize(
    "name, change",
    [
        ("q", lambda x: x[0]),  # wrong rank
        ("k", lambda x: x[:, :4]),  # T mismatch
        ("v", lambda x: x[:1]),  # B mismatch
        ("gate0", lambda x: x[..., None] if x.dim() == 3 else x[..., 0]),  # wrong rank
        ("gate1", lambda x: x[:, :, :1]),  # H mismatch
    ],
)
def test_kernel_bad_shapes(rule, name, change):
    chunked, _ = KERNELS[rule]
    kw, state = _bad_kernel_inputs(rule)
    if name.startswith("gate"):
        name = list(kw)[3 + int(name[-1])]
    kw[name] = change(kw[name])
    with pytest.raises(ValueError, match=rf"^{name}: expected"):
        chunked(*kw.values(), state=state)


def test_gdn2_bad_gate_axes():
    kw, state = _bad_kernel_inputs("gdn2")
    erase_on_v = dict(kw, erase=kw["write"])
    with pytest.raises(ValueError, match=r"^erase: expected shape \[B=2, T=5, H=2, K=8\]"):
        gated_delta_rule2_chunked(*erase_on_v.values(), state=state)
    write_on_k = dict(kw, write=kw["erase"])
    with pytest.raises(ValueError, match=r"^write: expected shape \[B=2, T=5, H=2, V=6\]"):
        gated_delta_rule2_chunked(*write_on_k.values(), state=state)


@pytest.mark.parametrize("rule", list(KERNELS))
def test_kernel_bad_reset_state_chunk(rule):
    chunked, step = KERNELS[rule]
    kw, state = _bad_kernel_inputs(rule)
    args = list(kw.values())
    with pytest.raises(ValueError, match="^reset: expected dtype torch.bool"):
        chunked(*args, reset=torch.zeros(2, 5))
    with pytest.raises(ValueError, match=r"^reset: expected shape \[B=2, T=5\]"):
        chunked(*args, reset=torch.zeros(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"^state: expected shape \[B=2, H=2, K=8, V=6\]"):
        chunked(*args, state=state[..., :5])
    with pytest.raises(ValueError, match="^chunk_size: expected a positive int"):
        chunked(*args, chunk_size=0)
    with pytest.raises(ValueError, match="^state: expected a tensor"):
        step(*(a[:, 0] for a in args), None)
    with pytest.raises(ValueError, match=r"^q: expected shape \[B, H, K\]"):
        step(*args, state)  # a sequence given to the step


# -- mixers ------------------------------------------------------------------------------------
D = 16


def make_mixer(cls, dtype, **options):
    torch.manual_seed(0)
    return cls(D, num_heads=2, **options).to(dtype)


def random_state(mixer, B, dtype, seed=2):
    gen = torch.Generator().manual_seed(seed)
    return mixer.init_state(B, dtype=dtype).apply(
        lambda s: torch.randn(s.shape, dtype=s.dtype, generator=gen)
    )


def mixer_loop(mixer, x, state, reset):
    ys = []
    for t in range(x.shape[1]):
        if reset is not None and reset[:, t].any():
            keep = (~reset[:, t]).to(x.dtype)
            state = state.apply(lambda s, keep=keep: s * keep.view(-1, *[1] * (s.dim() - 1)))
        y, state = mixer.step(x[:, t], state)
        ys.append(y)
    return torch.stack(ys, 1), state


@pytest.mark.parametrize("cls", MIXERS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("T", TS)
@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize("with_reset", [False, True])
@torch.no_grad()
def test_mixer_forward_equals_step_loop(cls, dtype, T, B, with_reset):
    mixer = make_mixer(cls, dtype)
    x = torch.randn(B, T, D, dtype=dtype, generator=torch.Generator().manual_seed(4))
    state = random_state(mixer, B, dtype)
    reset = random_reset(B, T) if with_reset else None
    y, s = mixer(x, state, reset)
    y_ref, s_ref = mixer_loop(mixer, x, state, reset)
    assert y.dtype == dtype and set(s.keys()) == set(state.keys())
    assert rel_rms(y, y_ref) <= TOL[dtype]
    for key in s.keys():
        assert s[key].shape == state[key].shape
        assert rel_rms(s[key], s_ref[key]) <= TOL[dtype], key


@pytest.mark.parametrize("cls", MIXERS)
@torch.no_grad()
def test_mixer_reset_equals_fresh_state(cls):
    mixer = make_mixer(cls, torch.float64)
    T, t0 = 100, 70
    x = torch.randn(2, T, D, dtype=torch.float64)
    reset = torch.zeros(2, T, dtype=torch.bool)
    reset[:, t0] = True
    y, s = mixer(x, random_state(mixer, 2, torch.float64), reset)
    y_fresh, s_fresh = mixer(x[:, t0:])
    assert rel_rms(y[:, t0:], y_fresh) <= 1e-12
    for key in s.keys():
        assert rel_rms(s[key], s_fresh[key]) <= 1e-12, key


@pytest.mark.parametrize("cls", MIXERS)
def test_mixer_long_sequence_stays_finite(cls):
    mixer = make_mixer(cls, torch.float32)
    x = torch.randn(1, 4096, D) * 3.0
    y, s = mixer(x)
    y.square().mean().backward()
    assert torch.isfinite(y).all()
    assert all(torch.isfinite(v).all() for v in s.values())
    assert all(torch.isfinite(p.grad).all() for p in mixer.parameters())


@pytest.mark.parametrize("cls", MIXERS)
def test_mixer_state_layout_and_width_option(cls):
    mixer = cls(D, num_heads=2, head_dim=4, expand_v=1.5, conv_size=3)
    shapes = {k: v.shape for k, v in mixer.init_state(5).items()}
    assert shapes == {"ssm": (5, 2, 4, 6), "conv": (5, 2, 8 + 8 + 12)}
    assert cls.width_option == "head_dim"

    def count(m):
        return sum(p.numel() for p in m.parameters())

    n8, n16, n32 = (count(cls(64, head_dim=h)) for h in (8, 16, 32))
    assert 1.8 < (n32 - n16) / (n16 - n8) < 2.6  # about linear in head_dim


@pytest.mark.parametrize("cls", MIXERS)
def test_mixer_bad_input(cls):
    mixer = make_mixer(cls, torch.float32)
    x = torch.randn(2, 5, D)
    with pytest.raises(ValueError, match=r"^x: expected shape \[B, T, D=16\]"):
        mixer(x[..., :8])
    with pytest.raises(ValueError, match="^reset: expected dtype torch.bool"):
        mixer(x, reset=torch.zeros(2, 5))
    other = cls(D, num_heads=2, head_dim=4).init_state(2)  # another size
    with pytest.raises(ValueError, match=r"^state\['ssm'\]: expected shape"):
        mixer(x, other)
    with pytest.raises(ValueError, match=r"^state\['ssm'\]: expected shape"):
        mixer.step(x[:, 0], other)
    with pytest.raises(ValueError, match="^state: expected the entries"):
        mixer(x, TensorDict({"ssm": mixer.init_state(2)["ssm"]}, batch_size=[2]))
    with pytest.raises(ValueError, match="^expand_v"):
        cls(D, num_heads=2, head_dim=3, expand_v=0.5)


@pytest.mark.parametrize("rule", ["mamba2", "mamba3", "gated_deltanet", "gated_deltanet2"])
def test_chunk_size_none_is_the_torch_kernels_default(rule):
    """A mixer built without ``chunk_size`` runs the torch kernels in chunks of
    ``TORCH_CHUNK_SIZE``: the same floats as asking for that size, other floats than chunks of 8
    (so the default is really used); a bad size fails at construction, naming the option."""
    from recat_rl.nn import build_mixer, mixer_class
    from recat_rl.ops._checks import TORCH_CHUNK_SIZE

    torch.manual_seed(0)
    opts = mixer_class(rule).example_options_at(32)
    default = build_mixer(rule, 32, **opts)
    assert default.chunk_size is None
    sized = {c: build_mixer(rule, 32, **opts, chunk_size=c) for c in (TORCH_CHUNK_SIZE, 8)}
    for m in sized.values():
        m.load_state_dict(default.state_dict())
    x = torch.randn(2, 3 * TORCH_CHUNK_SIZE - 5, 32)
    reset = torch.zeros(2, x.shape[1], dtype=torch.bool)
    reset[1, 40] = True
    with torch.no_grad():
        y = default(x, reset=reset)[0]
        assert torch.equal(y, sized[TORCH_CHUNK_SIZE](x, reset=reset)[0])
        y8 = sized[8](x, reset=reset)[0]
    assert not torch.equal(y, y8) and torch.allclose(y, y8, atol=1e-4)
    for bad in (0, True, 2.0):
        with pytest.raises(ValueError, match="^chunk_size: expected a positive int"):
            build_mixer(rule, 32, **opts, chunk_size=bad)
        with pytest.raises(ValueError, match="^chunk_size: expected a positive int or None"):
            mixer_class(rule)(32, **opts, chunk_size=bad)


@pytest.mark.parametrize("kernel", ["ssd", "mamba3"])
def test_a_bad_chunk_size_fails_before_a_fast_kernel_is_called(kernel, monkeypatch):
    """A fast backend (a GPU kernel, absent here) would read ``chunk_size=0`` as "its default":
    the size is refused before dispatch. The backend is a recording stand-in."""
    import recat_rl.ops.mamba3 as m3
    import recat_rl.ops.ssd as ssd
    from recat_rl.ops.mamba3 import mamba3_chunked
    from recat_rl.ops.ssd import ssd_chunked

    called = []
    module = ssd if kernel == "ssd" else m3
    monkeypatch.setattr(module, "fast_kernel", lambda *a: lambda *x, **k: called.append(k))
    B, T, H, P, N = 1, 5, 2, 3, 4
    x, dt = torch.randn(B, T, H, P), torch.rand(B, T, H)
    Bm, C = torch.randn(B, T, H, N), torch.randn(B, T, H, N)
    with pytest.raises(ValueError, match="^chunk_size: expected a positive int or None, got 0"):
        if kernel == "ssd":
            ssd_chunked(x, dt, -torch.rand(H), Bm, C, chunk_size=0)
        else:
            mamba3_chunked(x, dt, -torch.rand(B, T, H), Bm, C, torch.randn(B, T, H),
                           torch.randn(B, T, H, 1), chunk_size=0)  # fmt: skip
    assert not called
