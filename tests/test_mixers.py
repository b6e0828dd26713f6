"""The mixer contract of ``recat_rl.nn.mixers.base.Mixer``, checked on every rule via ``build_mixer``."""

from __future__ import annotations

import pytest
import torch

from conftest import rel_rms, step_loop
from recat_rl.nn import MIXERS, build_mixer, count_parameters, mixer_class

D = 32
RULES = sorted(MIXERS)
#: every rule's example options at width D, from its class (a new rule is covered by declaring
#: them in its mixer)
SMALL = {rule: mixer_class(rule).example_options_at(D) for rule in RULES}


def make(rule, dtype=torch.float32):
    return build_mixer(rule, D, **SMALL[rule]).to(dtype)


def test_every_rule_is_registered_and_builds():
    for rule in RULES:
        assert make(rule).rule == rule


@pytest.mark.parametrize("rule", RULES)
def test_every_rule_builds_its_example_options_at_every_declared_width(rule):
    cls = mixer_class(rule)
    assert cls.example_options, f"{rule}: no example_options"
    for width, options in cls.example_options.items():
        assert build_mixer(rule, width, **options).d_model == width
        assert cls.example_options_at(width) == options
        assert cls.example_options_at(width + 1) == options  # a width between two: the lower
    smallest = min(cls.example_options)
    assert cls.example_options_at(1) == cls.example_options[smallest]


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-6), (torch.float32, 2e-3)])
@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("with_reset", [False, True])
def test_forward_equals_step_loop(rule, dtype, tol, batch, with_reset):
    mixer = make(rule, dtype)
    with torch.no_grad():
        _, s0 = mixer(torch.randn(batch, 9, D, dtype=dtype))  # a non-trivial initial state
        for T in (1, 7, 63, 64, 65, 300):
            x = torch.randn(batch, T, D, dtype=dtype)
            reset = (torch.rand(batch, T) < 0.05) if with_reset else None
            y, s = mixer(x, s0, reset)
            y_loop, s_loop = step_loop(mixer.step, x, s0, reset)
            assert rel_rms(y, y_loop) <= tol, (rule, T)
            for key in s_loop.keys(include_nested=True, leaves_only=True):
                if key == "angle_lo":  # Mamba-3's rounding error of its angle: below an ulp
                    assert float((s[key] - s_loop[key]).abs().max()) <= 1e-6, (rule, T)
                    continue
                assert rel_rms(s[key].double(), s_loop[key].double()) <= tol, (rule, T, key)


@pytest.mark.parametrize("rule", RULES)
def test_reset_gives_a_fresh_start(rule):
    mixer = make(rule, torch.float64)
    B, T, t0 = 2, 40, 13
    x = torch.randn(B, T, D, dtype=torch.float64)
    reset = torch.zeros(B, T, dtype=torch.bool)
    reset[:, t0] = True
    with torch.no_grad():
        _, s0 = mixer(torch.randn(B, 5, D, dtype=torch.float64))
        y, _ = mixer(x, s0, reset)
        y_fresh, _ = mixer(x[:, t0:])
        y_noreset, _ = mixer(x, s0)
    torch.testing.assert_close(y[:, t0:], y_fresh)
    assert not torch.allclose(y_noreset[:, t0:], y_fresh)


@pytest.mark.parametrize("rule", RULES)
def test_long_sequence_is_finite_and_trains(rule):
    mixer = make(rule)
    x = torch.randn(1, 4096, D, requires_grad=True)
    y, state = mixer(x, reset=torch.rand(1, 4096) < 0.002)
    y.square().mean().backward()
    assert torch.isfinite(y).all()
    assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())
    assert all(torch.isfinite(p.grad).all() for p in mixer.parameters() if p.grad is not None)
    assert torch.isfinite(x.grad).all()


@pytest.mark.parametrize("rule", RULES)
def test_bad_input_raises_value_error_naming_it(rule):
    mixer = make(rule)
    state = mixer.init_state(2)
    with pytest.raises(ValueError, match=r"x: expected shape \[B, T, D=32\]"):
        mixer(torch.randn(2, 5))
    with pytest.raises(ValueError, match=r"x: expected shape \[B, D=32\]"):
        mixer.step(torch.randn(2, 5, D), state)
    with pytest.raises(ValueError, match="x"):
        mixer(torch.randn(2, 5, D + 1))
    with pytest.raises(ValueError, match="reset: expected dtype torch.bool"):
        mixer(torch.randn(2, 5, D), reset=torch.zeros(2, 5))
    with pytest.raises(ValueError, match="reset: expected shape"):
        mixer(torch.randn(2, 5, D), reset=torch.zeros(2, 6, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"state\["):  # a state for another batch size
        mixer.step(torch.randn(3, D), state)
    other = next(r for r in RULES if set(make(r).state_shapes()) != set(mixer.state_shapes()))
    with pytest.raises(ValueError, match="state: expected the entries"):
        mixer(torch.randn(2, 5, D), make(other).init_state(2))
    wider = {k: 2 * v if k == "hidden_size" else v for k, v in SMALL[rule].items()}
    bigger = build_mixer(rule, 2 * D, **wider).init_state(2)
    with pytest.raises(ValueError, match="state"):
        mixer.step(torch.randn(2, D), bigger)
    with pytest.raises(ValueError, match="x: expected a floating-point tensor"):
        mixer(torch.ones(2, 5, D, dtype=torch.long))
    with pytest.raises(ValueError, match="x: expected a floating-point tensor"):
        mixer.step(torch.ones(2, D, dtype=torch.int32), state)
    for empty in ((0, 5, D), (2, 0, D)):  # no rows, no steps
        with pytest.raises(ValueError, match="x: expected at least one row and one step"):
            mixer(torch.randn(*empty))


def test_unknown_rule_lists_the_known_ones():
    with pytest.raises(ValueError, match="mamba2"):
        build_mixer("mamba9", D)


@pytest.mark.parametrize("d_model", [64, 256])
def test_param_budget_matches_within_5_percent(d_model):
    """Any two rules at the same d_model can be matched in parameters (the paper's protocol)."""
    ref = count_parameters(build_mixer("mamba2", d_model, d_state=64, head_dim=32))
    for rule in RULES:
        opts = {k: v for k, v in SMALL[rule].items() if k not in ("num_heads", "hidden_size")}
        if rule in ("mamba2", "mamba3"):
            opts = dict(d_state=64, head_dim=32)
        m = build_mixer(rule, d_model, param_budget=ref, **opts)
        assert abs(count_parameters(m) / ref - 1) <= 0.05, rule


def test_state_accumulates_in_float32_for_low_precision_input():
    mixer = make("mamba2").to(torch.bfloat16)
    y, state = mixer(torch.randn(2, 10, D, dtype=torch.bfloat16))
    assert y.dtype == torch.bfloat16 and state["ssm"].dtype == torch.float32


def test_selfcheck_runs_every_registered_rule(capsys):
    """``recat-rl rules`` (and benchmarks/memory_rules.py) cover every rule in MIXERS."""
    from recat_rl.nn.mixers.selfcheck import main

    assert main(["--d-model", "64", "--T", "20", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert all(rule in out for rule in MIXERS) and "all rules agree" in out


def test_mamba3_mixer_step_is_the_kernel_step():
    """The Mamba-3 mixer's written-out step is :func:`recat_rl.ops.mamba3.mamba3_step` on the
    layer's inputs, the angle carried as its float32 pair: after 2,000 float32 steps the
    carried angles (``angle + angle_lo``) agree to 1e-9 rad (dropping ``angle_lo`` leaves a
    float32 rounding per step: ~1e-6 rad)."""
    from tensordict import TensorDict

    from recat_rl.ops.mamba3 import mamba3_step

    mixer = make("mamba3")

    def kernel_step(x_t, state):
        z, kin = mixer._inputs(x_t)
        y, s = mamba3_step(**kin, state=mixer._state(state), D=mixer.D)
        return mixer._out(y, z), TensorDict(s._asdict(), batch_size=[x_t.shape[0]])

    x = torch.randn(2, 2000, D)
    with torch.no_grad():
        y, s = step_loop(mixer.step, x, mixer.init_state(2), None)
        y_ref, s_ref = step_loop(kernel_step, x, mixer.init_state(2), None)
    assert rel_rms(y, y_ref) <= 1e-5
    carried = [t["angle"].double() + t["angle_lo"].double() for t in (s, s_ref)]
    gap = torch.remainder(carried[0] - carried[1] + torch.pi, 2 * torch.pi) - torch.pi
    assert float(gap.abs().max()) <= 1e-9
