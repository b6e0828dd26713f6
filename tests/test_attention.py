"""Causal attention with a bounded KV cache (kernel and mixer) and bidirectional attention."""

from __future__ import annotations

import re

import pytest
import torch
from tensordict import TensorDict

from conftest import step_loop, zero_rows
from recat_rl.nn.mixers.attention import BidirectionalAttention, CausalAttention
from recat_rl.ops.causal_attention import (
    KVCache,
    causal_attention_chunked,
    causal_attention_step,
    empty_cache,
    rotary,
)

TOL = {torch.float64: 1e-6, torch.float32: 2e-3}


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """The tensors here are tiny: intra-op threads only add synchronization, which dominates
    when the cores are shared (10x slower under load), so this module runs on one thread."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def rel_rms(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return ((a - b).pow(2).mean().sqrt() / b.pow(2).mean().sqrt().clamp_min(1e-30)).item()


def warm_state(mixer: CausalAttention, B: int, dtype: torch.dtype, steps: int = 6) -> TensorDict:
    """A non-empty state built by stepping random inputs; row b restarts at step b, so the rows
    hold different numbers of entries."""
    state = mixer.init_state(B, dtype=dtype)
    for t in range(steps):
        state = zero_rows(state, torch.arange(B) == t)
        _, state = mixer.step(torch.randn(B, mixer.d_model, dtype=dtype), state)
    return state


def random_reset(B: int, T: int, gen: torch.Generator) -> torch.Tensor:
    reset = torch.rand(B, T, generator=gen) < 0.1
    reset[:, T // 2] = T > 1
    return reset


def assert_same_state(a: TensorDict, b: TensorDict, tol: float) -> None:
    assert torch.equal(a["length"], b["length"])
    assert torch.equal(a["pos"], b["pos"])
    for key in ("k", "v"):
        assert rel_rms(a[key], b[key]) <= tol, key


# -- forward == loop of step -------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("context", ["larger", "smaller"])
@pytest.mark.parametrize("with_reset", [False, True])
@pytest.mark.parametrize("B", [1, 3])
@pytest.mark.parametrize("T", [1, 7, 63, 64, 65, 300])
def test_forward_equals_step_loop(T, B, with_reset, context, dtype):
    torch.manual_seed(T * 7 + B)
    L = T + 10 if context == "larger" else max(1, T // 3)
    mixer = CausalAttention(16, num_heads=2, max_context=L).to(dtype)
    state = warm_state(mixer, B, dtype)
    x = torch.randn(B, T, 16, dtype=dtype)
    reset = random_reset(B, T, torch.Generator().manual_seed(T)) if with_reset else None
    with torch.no_grad():
        y, s = mixer(x, state, reset)
        y_loop, s_loop = step_loop(mixer.step, x, state, reset)
    assert rel_rms(y, y_loop) <= TOL[dtype]
    assert_same_state(s, s_loop, TOL[dtype])


@pytest.mark.parametrize("block_size", [1, 5, 16])
@pytest.mark.parametrize("L", [7, 50])
def test_query_blocks_equal_step_loop(block_size, L):
    """The chunked kernel's query blocks (and the block that stops seeing the cache) are exact."""
    torch.manual_seed(block_size + L)
    B, T, H, Dh = 3, 40, 2, 4
    cache = empty_cache(B, L, H, Dh, dtype=torch.float64)
    for _ in range(9):
        cache = causal_attention_step(*torch.randn(3, B, H, Dh, dtype=torch.float64), cache)[1]
    q, k, v = torch.randn(3, B, T, H, Dh, dtype=torch.float64)
    reset = random_reset(B, T, torch.Generator().manual_seed(L))
    o, c = causal_attention_chunked(
        q, k, v, cache, reset=reset, rope_base=100.0, block_size=block_size
    )
    fresh, outs, c_loop = empty_cache(B, L, H, Dh, dtype=torch.float64), [], cache
    for t in range(T):
        r = reset[:, t]
        c_loop = KVCache(
            *(
                torch.where(r.view(-1, *[1] * (a.dim() - 1)), f, a)
                for a, f in zip(c_loop, fresh, strict=True)
            )
        )
        o_t, c_loop = causal_attention_step(q[:, t], k[:, t], v[:, t], c_loop, rope_base=100.0)
        outs.append(o_t)
    assert rel_rms(o, torch.stack(outs, 1)) <= 1e-12
    assert torch.equal(c.length, c_loop.length) and torch.equal(c.pos, c_loop.pos)
    assert rel_rms(c.k, c_loop.k) <= 1e-12 and rel_rms(c.v, c_loop.v) <= 1e-12


def test_step_with_more_entries_than_steps():
    """A cache whose length exceeds its position (e.g. ``pos`` rewritten by a caller) is still
    attended over in full by the step form, as by the chunked form."""
    torch.manual_seed(5)
    B, H, Dh, L = 2, 2, 4, 6
    cache = empty_cache(B, L, H, Dh, dtype=torch.float64)
    for _ in range(8):
        cache = causal_attention_step(*torch.randn(3, B, H, Dh, dtype=torch.float64), cache)[1]
    cache = cache._replace(pos=torch.tensor([1, 3]))
    q, k, v = torch.randn(3, B, H, Dh, dtype=torch.float64)
    o, c = causal_attention_step(q, k, v, cache)
    o_chunk, c_chunk = causal_attention_chunked(q[:, None], k[:, None], v[:, None], cache)
    assert rel_rms(o, o_chunk[:, 0]) <= 1e-12
    assert torch.equal(c.k, c_chunk.k) and torch.equal(c.length, c_chunk.length)


# -- agreement with plain softmax attention ----------------------------------------------------


@pytest.mark.parametrize("L", [12, 64])
def test_cache_matches_full_then_sliding_window_attention(L):
    """From an empty cache: full causal attention while it is not full, a window of L after."""
    torch.manual_seed(L)
    B, T, H, Dh = 2, 50, 2, 4
    q, k, v = torch.randn(3, B, T, H, Dh, dtype=torch.float64)
    p = torch.arange(T).expand(B, T)
    qr, kr = rotary(q, p, 1e4), rotary(k, p, 1e4)
    scores = torch.einsum("bthd,bshd->bhts", qr, kr) / Dh**0.5
    t, s = torch.arange(T)[:, None], torch.arange(T)
    scores = scores.masked_fill(~((s <= t) & (t - s < L)), float("-inf"))
    ref = torch.einsum("bhts,bshd->bthd", scores.softmax(-1), v)

    o, c = causal_attention_chunked(
        q, k, v, empty_cache(B, L, H, Dh, dtype=torch.float64), rope_base=1e4
    )
    cache, outs = empty_cache(B, L, H, Dh, dtype=torch.float64), []
    for i in range(T):
        o_t, cache = causal_attention_step(q[:, i], k[:, i], v[:, i], cache, rope_base=1e4)
        outs.append(o_t)
    assert rel_rms(o, ref) <= 1e-12
    assert rel_rms(torch.stack(outs, 1), ref) <= 1e-12
    n = min(T, L)  # the last n rotated keys, step p at slot p mod L
    ring = torch.arange(T - n, T) % L
    for got in (c, cache):
        assert got.length.tolist() == [n] * B and got.pos.tolist() == [T] * B
        assert rel_rms(got.k[:, ring], kr[:, T - n :]) <= 1e-12
        assert rel_rms(got.v[:, ring], v[:, T - n :]) <= 1e-12


def test_rotary_is_relative_and_keeps_norms():
    q, k = torch.randn(2, 5, 3, 8, dtype=torch.float64)
    p, s = torch.randint(0, 50, (2, 2, 5))
    shift = 1000

    def score(a, b):
        return (rotary(q, a, 1e4) * rotary(k, b, 1e4)).sum(-1)

    assert torch.allclose(score(p, s), score(p + shift, s + shift))
    assert not torch.allclose(score(p, s), score(p, s + 1))
    assert torch.allclose(rotary(q, p, 1e4).norm(dim=-1), q.norm(dim=-1))


# -- resets ------------------------------------------------------------------------------------


@pytest.mark.parametrize("L", [8, 100])
def test_reset_equals_fresh_state(L):
    torch.manual_seed(L)
    B, T, t0 = 3, 40, 13
    mixer = CausalAttention(16, num_heads=2, max_context=L).double()
    state = warm_state(mixer, B, torch.float64)
    x = torch.randn(B, T, 16, dtype=torch.float64)
    reset = torch.zeros(B, T, dtype=torch.bool)
    reset[:, t0] = True
    with torch.no_grad():
        y, s = mixer(x, state, reset)
        y_fresh, s_fresh = mixer(x[:, t0:])
        y_steps, _ = step_loop(
            mixer.step, x[:, t0:], mixer.init_state(B, dtype=torch.float64), None
        )
    assert rel_rms(y[:, t0:], y_fresh) <= 1e-12
    assert rel_rms(y_steps, y_fresh) <= 1e-12
    assert_same_state(s, s_fresh, 1e-12)
    assert rel_rms(y[:, :t0], mixer(x[:, :t0], state)[0]) <= 1e-12  # before t0: unaffected


# -- gradients and long sequences --------------------------------------------------------------


def test_gradcheck_chunked():
    torch.manual_seed(0)
    B, T, H, Dh, L = 2, 5, 1, 2, 3
    cache = empty_cache(B, L, H, Dh, dtype=torch.float64)
    for _ in range(2):
        cache = causal_attention_step(*torch.randn(3, B, H, Dh, dtype=torch.float64), cache)[1]
    reset = torch.zeros(B, T, dtype=torch.bool)
    reset[1, 3] = True
    inputs = [t.requires_grad_() for t in (*torch.randn(3, B, T, H, Dh, dtype=torch.float64),)]
    ck, cv = cache.k.clone().requires_grad_(), cache.v.clone().requires_grad_()

    def f(q, k, v, ck, cv):
        c = KVCache(ck, cv, cache.length, cache.pos)
        o, new = causal_attention_chunked(q, k, v, c, reset=reset, rope_base=10.0, block_size=2)
        return o, new.k, new.v

    assert torch.autograd.gradcheck(f, (*inputs, ck, cv))


def test_gradients_finite():
    torch.manual_seed(1)
    mixer = CausalAttention(16, num_heads=2, max_context=16)
    x = torch.randn(2, 64, 16, requires_grad=True)
    reset = random_reset(2, 64, torch.Generator().manual_seed(1))
    y, s = mixer(x, warm_state(mixer, 2, torch.float32), reset)
    (y.square().sum() + s["k"].sum()).backward()
    grads = [x.grad, *(p.grad for p in mixer.parameters())]
    assert all(g is not None and torch.isfinite(g).all() and g.abs().sum() > 0 for g in grads)


@pytest.mark.parametrize("L", [512, 4096])
def test_long_sequence_finite(L):
    torch.manual_seed(2)
    mixer = CausalAttention(16, num_heads=2, max_context=L)
    with torch.no_grad():
        y, s = mixer(torch.randn(1, 4096, 16))
        y_next, s = mixer.step(torch.randn(1, 16), s)
    assert torch.isfinite(y).all() and torch.isfinite(y_next).all()
    assert s["length"].item() == min(4097, L) and s["pos"].item() == 4097


# -- bad input ---------------------------------------------------------------------------------


def _kernel_args(B=2, T=5, H=2, Dh=4, L=3):
    return (*torch.randn(3, B, T, H, Dh), empty_cache(B, L, H, Dh))


def _bad_chunked_cases():
    q, k, v, c = _kernel_args()
    return [
        ((q[:, 0], k, v, c), {}, "q", "[B, T, H, Dh]"),
        ((q, k[:, :4], v, c), {}, "k", "[B=2, T=5, H=2, Dh=4]"),
        ((q, k, v[..., :3], c), {}, "v", "[B=2, T=5, H=2, Dh=4]"),
        ((q, k, v, c), {"reset": torch.zeros(2, 5)}, "reset", "torch.bool"),
        ((q, k, v, c), {"reset": torch.zeros(2, 4, dtype=torch.bool)}, "reset", "[B=2, T=5]"),
        ((q, k, v, empty_cache(2, 3, 1, 4)), {}, "cache.k", "[B=2, L, H=2, Dh=4]"),
        ((q, k, v, c._replace(v=torch.zeros(2, 4, 2, 4))), {}, "cache.v", "[B=2, L=3, H=2, Dh=4]"),
        ((q, k, v, c._replace(length=c.length.int())), {}, "cache.length", "torch.int64"),
        ((q, k, v, c._replace(pos=torch.zeros(3, dtype=torch.long))), {}, "cache.pos", "[B=2]"),
        ((q, k, v, (c.k, c.v, c.length, c.pos)), {}, "cache", "KVCache"),
        (
            (q[..., :3], k[..., :3], v[..., :3], empty_cache(2, 3, 2, 3)),
            {"rope_base": 1e4},
            "q",
            "even",
        ),
    ]


@pytest.mark.parametrize("case", range(len(_bad_chunked_cases())))
def test_bad_kernel_input(case):
    args, kwargs, name, expected = _bad_chunked_cases()[case]
    with pytest.raises(ValueError, match=rf"^{re.escape(name)}\b.*{re.escape(expected)}"):
        causal_attention_chunked(*args, **kwargs)


def test_bad_step_input():
    q, k, v, c = _kernel_args()
    with pytest.raises(ValueError, match=re.escape("q: expected shape [B, H, Dh]")):
        causal_attention_step(q, k, v, c)
    with pytest.raises(ValueError, match=re.escape("cache.k: expected shape [B=2, L, H=2, Dh=4]")):
        causal_attention_step(q[:, 0], k[:, 0], v[:, 0], empty_cache(2, 3, 4, 2))


def test_bad_mixer_input():
    mixer = CausalAttention(16, num_heads=2, max_context=8)
    x = torch.randn(2, 5, 16)
    with pytest.raises(ValueError, match=re.escape("x: expected shape [B, T, D=16]")):
        mixer(x[0])
    with pytest.raises(ValueError, match="reset: expected dtype torch.bool"):
        mixer(x, reset=torch.zeros(2, 5, dtype=torch.long))
    other_L = CausalAttention(16, num_heads=2, max_context=4).init_state(2)
    with pytest.raises(
        ValueError, match=re.escape("state['k']: expected shape [*=2, *=8, *=2, *=8]")
    ):
        mixer(x, other_L)
    other_heads = CausalAttention(16, num_heads=4, max_context=8).init_state(2)
    with pytest.raises(
        ValueError, match=re.escape("state['k']: expected shape [*=2, *=8, *=2, *=8]")
    ):
        mixer.step(x[:, 0], other_heads)
    with pytest.raises(ValueError, match="state: expected the entries"):
        mixer(x, TensorDict({"ssm": torch.zeros(2, 3)}, batch_size=[2]))
    with pytest.raises(ValueError, match="head_dim"):
        CausalAttention(16, num_heads=3)


def test_parameters_scale_with_head_dim():
    for head_dim in (4, 8, 32):
        mixer = CausalAttention(16, num_heads=2, head_dim=head_dim)
        assert sum(p.numel() for p in mixer.parameters()) == 4 * 16 * 2 * head_dim


# -- bidirectional attention -------------------------------------------------------------------


def test_bidirectional_permutation_equivariant_and_non_causal():
    torch.manual_seed(3)
    attn = BidirectionalAttention(16, num_heads=4)
    x = torch.randn(2, 7, 16)
    perm = torch.randperm(7)
    with torch.no_grad():
        y = attn(x)
        assert torch.allclose(attn(x[:, perm]), y[:, perm], atol=1e-6)
        x2 = x.clone()
        x2[:, -1] += 1.0
        assert not torch.allclose(attn(x2)[:, 0], y[:, 0])


def test_bidirectional_padding_equals_truncation():
    torch.manual_seed(4)
    attn = BidirectionalAttention(16, num_heads=4).double()
    x = torch.randn(2, 9, 16, dtype=torch.float64)
    pad = torch.zeros(2, 9, dtype=torch.bool)
    pad[0, 6:] = True
    with torch.no_grad():
        y = attn(x, pad)
        assert rel_rms(y[0, :6], attn(x[:1, :6])[0]) <= 1e-12
        assert rel_rms(y[1], attn(x[1:])[0]) <= 1e-12


def test_bidirectional_bad_input():
    attn = BidirectionalAttention(16, num_heads=4)
    x = torch.randn(2, 5, 16)
    with pytest.raises(ValueError, match=re.escape("x: expected shape [B, N, D=16]")):
        attn(x[..., :8])
    with pytest.raises(ValueError, match=re.escape("key_padding_mask: expected shape [B=2, N=5]")):
        attn(x, torch.zeros(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="key_padding_mask: expected dtype torch.bool"):
        attn(x, torch.zeros(2, 5))
    with pytest.raises(ValueError, match="key_padding_mask: every row"):
        attn(x, torch.ones(2, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="num_heads"):
        BidirectionalAttention(16, num_heads=3)
