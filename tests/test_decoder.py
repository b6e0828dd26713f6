"""Flow-matching helpers, the action normalizer and the flow-matching action decoder."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from recat_rl.data.stats import compute_stats
from recat_rl.modules.configuration import PolicyConfig
from recat_rl.nn.decoder.flow_matching import (
    euler_sample,
    flow_matching_loss,
    interpolate,
    sample_tau,
    target_velocity,
)
from recat_rl.nn.decoder.transformer import CONDITIONINGS, FlowMatchingDecoder
from recat_rl.nn.normalizer import ActionNormalizer

D_A, K, Z_DIM, M_DIM = 3, 4, 16, 24


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny tensors: intra-op threads only add synchronization on shared cores."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def tiny(conditioning: str = "cross_attention", **kw) -> FlowMatchingDecoder:
    """z and m of different widths, so that a swap of the two is caught."""
    opts = dict(horizon=K, d_model=32, cond_dim=Z_DIM, num_blocks=3, num_heads=4, memory_dim=M_DIM)
    return FlowMatchingDecoder(D_A, conditioning=conditioning, **{**opts, **kw})


def inputs(batch: int = 2, n_tokens: int | None = None, seed: int = 0):
    g = gen(seed)
    actions = torch.randn(batch, K, D_A, generator=g)
    shape = (batch,) if n_tokens is None else (batch, n_tokens)
    z = torch.randn(*shape, Z_DIM, generator=g)
    m = torch.randn(*shape, M_DIM, generator=g)
    return actions, z, m


def train_steps(dec, actions, z, m, steps: int, lr: float = 1e-2) -> list[float]:
    opt = torch.optim.Adam(dec.parameters(), lr=lr)
    g, losses = gen(1), []
    for _ in range(steps):
        loss = dec.loss(actions, z, m, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def modulation_layers(dec: FlowMatchingDecoder) -> list[torch.nn.Linear]:
    layers = [b.modulation[1] for b in dec.blocks] + [dec.final_modulation[1]]
    return layers + [b.m_mod for b in dec.blocks if b.m_mod is not None]


# ----------------------------------------------------------------------------- flow helpers
def test_interpolant_and_target():
    noise, actions = torch.randn(2, K, D_A), torch.randn(2, K, D_A)
    assert torch.equal(interpolate(noise, actions, torch.zeros(2)), noise)
    assert torch.allclose(interpolate(noise, actions, torch.ones(2)), actions)
    x = interpolate(noise, actions, torch.tensor([0.25, 0.75]))
    assert torch.allclose(x[1], 0.25 * noise[1] + 0.75 * actions[1])
    assert torch.equal(target_velocity(noise, actions), actions - noise)


@pytest.mark.parametrize("num_steps", [1, 4, 7])
def test_euler_follows_the_exact_field_onto_the_data(num_steps):
    # for one data point the marginal field is (A - x) / (1 - tau); Euler on the tau grid
    # i / N stays on the straight path and lands on A for every N (a grid ending at 1 would
    # divide by zero, one starting late would miss)
    noise, actions = torch.randn(2, K, D_A), torch.randn(2, K, D_A)
    taus = []

    def field(x, tau):
        taus.append(tau)
        return (actions - x) / (1 - tau)[:, None, None]

    out = euler_sample(field, noise, num_steps)
    assert torch.allclose(out, actions, atol=1e-5)
    assert [t[0].item() for t in taus] == pytest.approx([i / num_steps for i in range(num_steps)])
    assert all(t.shape == (2,) for t in taus)


@pytest.mark.parametrize("bad", [0, -1, 2.0])
def test_euler_rejects_bad_num_steps(bad):
    with pytest.raises(ValueError, match="num_steps"):
        euler_sample(lambda x, t: x, torch.zeros(1, 2), bad)


def test_tau_uniform():
    tau = sample_tau(20_000, generator=gen(0))
    assert tau.shape == (20_000,) and tau.dtype == torch.float32
    assert bool((tau >= 0).all() and (tau <= 1).all())
    assert abs(tau.mean().item() - 0.5) < 0.01
    assert torch.equal(tau, sample_tau(20_000, generator=gen(0)))
    assert not torch.equal(tau, sample_tau(20_000, generator=gen(1)))


@pytest.mark.parametrize("alpha,beta", [(1.5, 1.0), (0.5, 2.0), (3.0, 3.0)])
def test_tau_beta_has_the_documented_moments(alpha, beta):
    # tau = 1 - u, u ~ Beta(alpha, beta): E[tau] = beta / (alpha + beta)
    n = 40_000
    tau = sample_tau(n, distribution="beta", alpha=alpha, beta=beta, generator=gen(0)).double()
    assert bool((tau >= 0).all() and (tau <= 1).all())
    s = alpha + beta
    var = alpha * beta / (s**2 * (s + 1))
    assert abs(tau.mean().item() - beta / s) < 5 * math.sqrt(var / n)
    assert abs(tau.var().item() / var - 1) < 0.05
    # the density of tau is proportional to (1 - tau)^(alpha - 1) tau^(beta - 1): compare the
    # empirical CDF with the integral of that density (trapezoid on a fine grid)
    log_norm = math.lgamma(s) - math.lgamma(alpha) - math.lgamma(beta)
    for q in (0.2, 0.5, 0.8):
        t = torch.linspace(0, q, 200_001, dtype=torch.float64)
        pdf = torch.exp(log_norm + (alpha - 1) * torch.log1p(-t) + (beta - 1) * torch.log(t))
        cdf = torch.trapezoid(torch.nan_to_num(pdf), t).item()
        assert abs((tau <= q).double().mean().item() - cdf) < 0.01
    again = sample_tau(n, distribution="beta", alpha=alpha, beta=beta, generator=gen(0))
    assert torch.equal(tau.float(), again)


def test_tau_bad_arguments():
    with pytest.raises(ValueError, match="distribution.*'uniform', 'beta'"):
        sample_tau(3, distribution="logit_normal")
    with pytest.raises(ValueError, match="alpha"):
        sample_tau(3, distribution="beta", alpha=0.0)


def test_loss_is_the_mean_over_valid_elements():
    v, noise, actions = torch.randn(3, 2, K, D_A).unbind(0)
    pad = torch.zeros(2, K, dtype=torch.bool)
    pad[0, 2:] = True
    err = (v - (actions - noise)).pow(2)
    expect = (err[0, :2].sum() + err[1].sum()) / ((2 + K) * D_A)
    assert torch.allclose(flow_matching_loss(v, noise, actions, pad), expect)
    assert torch.allclose(flow_matching_loss(v, noise, actions), err.mean())
    poisoned = actions.clone()
    poisoned[0, 2:] = float("nan")
    assert torch.allclose(flow_matching_loss(v, noise, poisoned, pad), expect)


def test_loss_all_padded_is_zero_with_finite_gradient():
    v = torch.randn(2, K, D_A, requires_grad=True)
    loss = flow_matching_loss(
        v, torch.randn(2, K, D_A), torch.randn(2, K, D_A), torch.ones(2, K, dtype=torch.bool)
    )
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(v.grad, torch.zeros_like(v))


def test_loss_bad_shapes():
    x = torch.zeros(2, K, D_A)
    with pytest.raises(ValueError, match="velocity"):
        flow_matching_loss(torch.zeros(2, K, D_A + 1), x, x)
    with pytest.raises(ValueError, match="pad_mask"):
        flow_matching_loss(x, x, x, torch.zeros(2, K + 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="pad_mask.*bool"):
        flow_matching_loss(x, x, x, torch.zeros(2, K))
    with pytest.raises(ValueError, match="tau"):
        interpolate(x, x, torch.zeros(3))


# ----------------------------------------------------------------------------- normalizer
@pytest.mark.parametrize("mode", ["mean_std", "min_max", "quantile"])
def test_normalizer_round_trip(mode):
    x = torch.randn(500, D_A) * torch.tensor([1.0, 5.0, 0.1]) + torch.tensor([2.0, -1.0, 0.0])
    stats = compute_stats(TensorDict({"action": x}, [500]), keys=["action"])["action"]
    norm = ActionNormalizer.from_stats(stats, mode=mode)
    assert norm.fitted and norm.action_dim == D_A
    y = norm.normalize(x)
    assert torch.allclose(norm.unnormalize(y), x, atol=1e-5)
    if mode == "mean_std":
        assert torch.allclose(y.mean(0), torch.zeros(D_A), atol=1e-5)
        assert torch.allclose(y.std(0, correction=0), torch.ones(D_A), atol=1e-4)
    if mode == "min_max":
        assert torch.allclose(y.min(0).values, -torch.ones(D_A), atol=1e-6)
        assert torch.allclose(y.max(0).values, torch.ones(D_A), atol=1e-6)


def test_normalizer_travels_in_the_state_dict():
    stats = {"mean": torch.tensor([1.0, 2.0]), "std": torch.tensor([3.0, 4.0])}
    fitted = ActionNormalizer.from_stats(stats)
    fresh = ActionNormalizer(2)
    assert not fresh.fitted
    fresh.load_state_dict(fitted.state_dict())
    x = torch.randn(5, 2)
    assert fresh.fitted and torch.equal(fresh.normalize(x), fitted.normalize(x))
    assert set(fitted.state_dict()) >= {"mean", "std", "min", "max"}


def test_normalizer_constant_dimension_uses_eps():
    stats = {"mean": torch.tensor([0.5, 0.0]), "std": torch.tensor([0.0, 1.0]),
             "min": torch.tensor([0.5, -1.0]), "max": torch.tensor([0.5, 1.0])}  # fmt: skip
    for mode in ("mean_std", "min_max"):
        norm = ActionNormalizer.from_stats(stats, mode=mode)
        x = torch.tensor([[0.5, 0.3]])
        y = norm.normalize(x)
        assert torch.isfinite(y).all() and y[0, 0].item() == 0.0
        assert torch.allclose(norm.unnormalize(y), x)
        # whatever the model outputs for the constant dimension maps back onto the constant
        out = norm.unnormalize(torch.tensor([[1.0, 0.0]]))
        assert abs(out[0, 0].item() - 0.5) <= 2e-6


def test_normalizer_errors():
    with pytest.raises(ValueError, match="statistics missing"):
        ActionNormalizer(3).normalize(torch.zeros(1, 3))
    with pytest.raises(ValueError, match="statistics missing.*min"):
        ActionNormalizer(3, mode="min_max").unnormalize(torch.zeros(1, 3))
    mean_std = {"mean": torch.zeros(4), "std": torch.ones(4)}
    with pytest.raises(ValueError, match=r"\(4,\).*action_dim=3"):
        ActionNormalizer(3, stats=mean_std)
    with pytest.raises(ValueError, match=r"\(4,\).*action_dim=3"):
        ActionNormalizer.from_stats(mean_std, action_dim=3)
    with pytest.raises(ValueError, match="statistics missing.*'max'"):
        ActionNormalizer.from_stats({"min": torch.zeros(3)}, mode="min_max")
    with pytest.raises(ValueError, match="mode.*'mean_std', 'min_max'"):
        ActionNormalizer(3, mode="minmax")
    with pytest.raises(ValueError, match=r"x: expected shape \[..., action_dim=4\]"):
        ActionNormalizer.from_stats(mean_std).normalize(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="finite"):
        ActionNormalizer.from_stats(
            {"mean": torch.zeros(2), "std": torch.tensor([1.0, float("nan")])}
        )


# ----------------------------------------------------------------------------- decoder
@pytest.mark.parametrize("n_tokens", [None, 3], ids=["one_token", "three_tokens"])
@pytest.mark.parametrize("conditioning", CONDITIONINGS)
def test_every_variant_builds_trains_and_samples(conditioning, n_tokens):
    dec = tiny(conditioning)
    actions, z, m = inputs(n_tokens=n_tokens)
    before = [p.detach().clone() for p in dec.parameters()]
    (loss,) = train_steps(dec, actions, z, m, steps=1)
    assert math.isfinite(loss) and loss > 0
    # the first step moves the adaLN gates (zero at init, so the gated sub-layers themselves
    # get no gradient yet) and the output projection
    moved = {
        name
        for (name, p), old in zip(dec.named_parameters(), before, strict=True)
        if not torch.equal(p, old)
    }
    gates = {f"blocks.{i}.modulation.1.weight" for i in range(len(dec.blocks))}
    assert gates | {"output_proj.weight", "final_modulation.1.weight"} <= moved
    out = dec.sample(z, m, num_steps=4, generator=gen(0))
    assert out.shape == (2, K, D_A) and torch.isfinite(out).all()
    v = dec.velocity(torch.randn(2, K, D_A), torch.rand(2), z, m)
    assert v.shape == (2, K, D_A)


def test_memory_paths_per_variant():
    def m_attn_blocks(c):
        return [b.m_attn is not None for b in tiny(c).blocks]

    assert m_attn_blocks("cross_attention") == [True, True, True]
    assert m_attn_blocks("late_fusion") == [False, True, True]
    for c in ("adaln", "scale", "gate", "none"):
        assert m_attn_blocks(c) == [False, False, False]
    assert tiny("adaln").m_to_cond is not None
    assert all(b.m_mod is not None for b in tiny("gate").blocks)
    none = tiny("none")
    assert none.m_norm is None and all(b.m_mod is None for b in none.blocks)
    n_params = {c: tiny(c).num_parameters()[0] for c in CONDITIONINGS}
    assert n_params["none"] < n_params["late_fusion"] < n_params["cross_attention"]


@pytest.mark.parametrize("conditioning", CONDITIONINGS)
def test_zero_init_blocks_start_as_identity(conditioning):
    dec = tiny(conditioning)
    for layer in modulation_layers(dec):
        assert torch.equal(layer.weight, torch.zeros_like(layer.weight))
        assert torch.equal(layer.bias, torch.zeros_like(layer.bias))
    # every block is the identity and the output modulation is off: the velocity depends on the
    # noisy chunk only, not on tau, z or m
    x = torch.randn(2, K, D_A)
    _, z, m = inputs(n_tokens=2)
    _, z2, m2 = inputs(n_tokens=2, seed=5)
    v = dec.velocity(x, torch.tensor([0.1, 0.9]), z, m)
    assert torch.allclose(v, dec.velocity(x, torch.tensor([0.7, 0.2]), z2, m2), atol=1e-6)
    assert not torch.allclose(v, dec.velocity(x.flip(0), torch.tensor([0.1, 0.9]), z, m))


@pytest.mark.parametrize("conditioning", CONDITIONINGS)
def test_the_decoder_sees_m_unless_none(conditioning):
    dec = tiny(conditioning)
    actions, z, m = inputs(n_tokens=2)
    # one Adam step opens the gates (and the cross-attention path); two more reach the
    # memory modulations of adaln / scale / gate, which are gated by the z path
    steps = 1 if conditioning == "cross_attention" else 3
    train_steps(dec, actions, z, m, steps=steps)
    x, tau = torch.randn(2, K, D_A), torch.rand(2)
    v = dec.velocity(x, tau, z, m)
    v_other = dec.velocity(x, tau, z, torch.randn_like(m))
    if conditioning == "none":
        assert torch.equal(v, v_other) and torch.equal(v, dec.velocity(x, tau, z))
    else:
        assert (v - v_other).abs().max().item() > 1e-4
    # z always matters
    assert (v - dec.velocity(x, tau, torch.randn_like(z), m)).abs().max().item() > 1e-4


def test_memory_dropout_in_training_only():
    dec = tiny(memory_dropout=1.0)
    actions, z, m = inputs()
    train_steps(dec, actions, z, m, steps=2)
    other = torch.randn_like(m)

    def loss(mm):
        return dec.loss(actions, z, mm, generator=gen(3)).item()

    dec.train()
    assert loss(m) == loss(other)  # every sample's m is dropped
    dec.eval()
    assert loss(m) != loss(other)  # never in eval mode
    half = tiny(memory_dropout=0.5)
    train_steps(half, actions, z, m, steps=2)
    half.train()
    _, zb, mb = inputs(batch=64)
    ab = torch.randn(64, K, D_A)
    assert half.loss(ab, zb, mb, generator=gen(3)) != half.loss(
        ab, zb, mb.flip(0), generator=gen(3)
    )
    with pytest.raises(ValueError, match="memory_dropout.*'none'"):
        tiny("none", memory_dropout=0.1)
    with pytest.raises(ValueError, match="memory_dropout"):
        tiny(memory_dropout=1.5)


def test_padded_steps_do_not_affect_the_loss():
    dec = tiny()
    actions, z, m = inputs()
    train_steps(dec, actions, z, m, steps=2)
    pad = torch.zeros(2, K, dtype=torch.bool)
    pad[0, 1:] = True
    pad[1, 3:] = True
    ref = dec.loss(actions, z, m, pad, generator=gen(4))
    changed = actions.clone()
    changed[pad] = torch.randn(int(pad.sum()), D_A) * 100
    assert torch.equal(dec.loss(changed, z, m, pad, generator=gen(4)), ref)
    changed[pad] = float("nan")
    assert torch.equal(dec.loss(changed, z, m, pad, generator=gen(4)), ref)
    valid = actions.clone()
    valid[1, 0] += 1.0
    assert not torch.equal(dec.loss(valid, z, m, pad, generator=gen(4)), ref)
    all_pad = torch.ones(2, K, dtype=torch.bool)
    assert dec.loss(changed, z, m, all_pad, generator=gen(4)).item() == 0.0


def test_sampling_is_reproducible_under_a_seed():
    dec = tiny()
    actions, z, m = inputs()
    train_steps(dec, actions, z, m, steps=2)
    a = dec.sample(z, m, generator=gen(7))
    assert torch.equal(a, dec.sample(z, m, generator=gen(7)))
    assert not torch.allclose(a, dec.sample(z, m, generator=gen(8)))
    l1 = dec.loss(actions, z, m, generator=gen(7))
    assert torch.equal(l1, dec.loss(actions, z, m, generator=gen(7)))
    assert not torch.equal(l1, dec.loss(actions, z, m, generator=gen(8)))


def test_overfits_fixed_chunks_and_samples_them():
    """Four fixed chunks, each conditioned on its own z: the loss goes to near zero and 4 Euler
    steps from fresh noise land on the chunk that belongs to each z."""
    g = gen(0)
    k, d_a = 8, 2
    chunks = torch.randn(4, k, d_a, generator=g)
    z = torch.randn(4, 16, generator=g)
    m = torch.randn(1, 2, 16, generator=g)
    dec = FlowMatchingDecoder(d_a, horizon=k, d_model=32, cond_dim=16, num_blocks=1, num_heads=2)
    rep, steps = 16, 600
    ab, zb, mb = chunks.repeat(rep, 1, 1), z.repeat(rep, 1), m.expand(4 * rep, 2, 16)
    opt = torch.optim.Adam(dec.parameters(), lr=5e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=5e-3, total_steps=steps, pct_start=0.1)
    first = None
    for _ in range(steps):
        loss = dec.loss(ab, zb, mb, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        first = loss.item() if first is None else first
    dec.eval()
    with torch.no_grad():
        final = torch.stack([dec.loss(ab, zb, mb, generator=gen(s)) for s in range(4)]).mean()
    assert first > 1.0 and final.item() < 0.05
    out = dec.sample(z, mb[:4], num_steps=4, generator=gen(9))
    assert (out - chunks).abs().max().item() < 0.2
    assert (out - chunks).pow(2).mean().sqrt().item() < 0.1
    # each z gets its own chunk, not an average
    wrong = (out - chunks.roll(1, dims=0)).pow(2).mean().sqrt().item()
    assert wrong > 1.0


def test_presets():
    with torch.device("meta"):
        paper = FlowMatchingDecoder(8)  # the defaults are the paper preset's sizes
        from_config = PolicyConfig(preset="paper").build().decoder
    assert len(paper.blocks) == 4 and paper.horizon == 16 and paper.d_model == 768
    assert paper.num_parameters() == from_config.num_parameters()
    total, trainable = paper.num_parameters()
    assert total == trainable > 50_000_000
    small = PolicyConfig(preset="small").override({"decoder.conditioning": "late_fusion"})
    small = small.build().decoder
    assert small.d_model == small.cond_dim == 128 and small.conditioning == "late_fusion"
    assert small.num_parameters()[0] < 5_000_000


def test_bad_arguments_name_themselves():
    dec = tiny()
    actions, z, m = inputs()
    tau = torch.rand(2)
    cases = [
        ("x_tau.*d_a=3", lambda: dec.velocity(torch.zeros(2, K, D_A + 1), tau, z, m)),
        ("x_tau.*K=4", lambda: dec.velocity(torch.zeros(2, K + 1, D_A), tau, z, m)),
        ("tau.*B=2", lambda: dec.velocity(actions, torch.rand(3), z, m)),
        ("tau.*floating", lambda: dec.velocity(actions, torch.zeros(2, dtype=torch.long), z, m)),
        ("z.*z_dim=16", lambda: dec.velocity(actions, tau, m, m)),
        ("z.*B=2", lambda: dec.velocity(actions, tau, z[:1], m)),
        ("m.*m_dim=24", lambda: dec.velocity(actions, tau, z, z)),
        ("m.*required", lambda: dec.velocity(actions, tau, z)),
        ("z.*got \\(2, 1, 1, 16\\)", lambda: dec.velocity(actions, tau, z[:, None, None], m)),
        ("actions.*d_a=3", lambda: dec.loss(actions[..., :2], z, m)),
        ("pad_mask.*K=4", lambda: dec.loss(actions, z, m, torch.zeros(2, 3, dtype=torch.bool))),
        ("pad_mask.*bool", lambda: dec.loss(actions, z, m, torch.zeros(2, K))),
        ("num_steps", lambda: dec.sample(z, m, num_steps=0)),
        ("m.*m_dim=24", lambda: dec.sample(z, z)),
        ("m.*m_dim=24", lambda: tiny("none").velocity(actions, tau, z, z)),
        ("conditioning.*'cross_attention'.*'none'", lambda: tiny("film")),
        ("tau_distribution", lambda: tiny(tau_distribution="gaussian")),
        ("num_heads.*d_model=32", lambda: tiny(num_heads=5)),
        ("memory_dim", lambda: tiny(memory_dim=0)),
    ]
    for pattern, call in cases:
        with pytest.raises(ValueError, match=pattern):
            call()


def test_beta_tau_decoder_trains():
    dec = tiny(tau_distribution="beta")
    losses = train_steps(dec, *inputs(), steps=2)
    assert all(math.isfinite(v) for v in losses)
