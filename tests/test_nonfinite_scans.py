"""Non-finite inputs keep causality and episode isolation in every rule (issue 19, item 1).

One non-finite value at t=100 and a reset at t=110 (T=200): the outputs before t=100 and from
t=110 on -- and the final state -- are finite and equal to the clean run's, in the chunked scan
and in the step loop; the bad step itself stays non-finite (nothing is hidden); the other row of
the batch is untouched. Also with the bad value in each kind of input and in the initial state,
and for the Mamba-3 layer.
"""

from __future__ import annotations

import math

import pytest
import torch

from recat_rl.nn import build_mixer
from test_reference_rules import RULES, make_case, run_chunked, run_step_loop

T, BAD, RESET = 200, 100, 110
INPUTS = {
    "ssd": ["x", "dt", "B", "C"],
    "mamba3": ["x", "dt", "A", "B", "C", "trap", "angles"],
    "gated_deltanet": ["q", "k", "v", "log_alpha", "beta"],
    "gated_deltanet2": ["q", "k", "v", "log_decay", "erase", "write"],
}
CASES = [(rule, name) for rule in RULES for name in INPUTS[rule]]
SATURATING = {("mamba3", "trap"), ("mamba3", "angles")}  # sigmoid / tanh of +-inf: valid


def run(form, rule, d, c, state, reset):
    """Chunks of 16 steps: t=96..111 share one chunk, so the bad step, the steps before it and
    the reset meet inside a chunk."""
    if form == "chunked":
        return run_chunked(rule, d, c, state, reset)
    return run_step_loop(rule, d, c, state, reset)


def spoil(d, name, value):
    bad = {k: v.clone() for k, v in d.items()}
    bad[name][0, BAD].view(-1)[0] = value
    return bad


def check_isolated(y, states, y_clean, states_clean, exact, hidden_ok=False):
    """Row 0: finite and equal to the clean run outside [BAD, RESET); row 1 untouched; the bad
    step non-finite unless ``hidden_ok`` (a saturated gate: then it is finite)."""
    same = torch.equal if exact else (lambda a, b: torch.allclose(a, b, rtol=1e-5, atol=1e-6))
    for part in (slice(0, BAD), slice(RESET, T)):
        assert torch.isfinite(y[0, part]).all()
        assert same(y[0, part], y_clean[0, part])
    assert torch.isfinite(y[0, BAD]).all() == hidden_ok  # the bad step is not hidden
    assert same(y[1], y_clean[1])
    for s, s_clean in zip(states, states_clean, strict=True):  # the last step is after the reset
        assert torch.isfinite(s).all() and same(s, s_clean)


@pytest.mark.parametrize("form", ["chunked", "step"])
@pytest.mark.parametrize("rule,name", CASES)
@pytest.mark.parametrize("value", [math.nan, math.inf])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_one_bad_input_spoils_only_its_episode(form, rule, name, value, dtype):
    d, c, state = make_case(rule, T)
    d, c = ({k: v.to(dtype) for k, v in z.items()} for z in (d, c))
    state = tuple(s.to(dtype) for s in state)
    reset = torch.zeros(2, T, dtype=torch.bool)
    reset[:, RESET] = True
    d, state = {k: v[:2] for k, v in d.items()}, tuple(s[:2] for s in state)
    y_clean, s_clean = run(form, rule, d, c, state, reset)
    y, s = run(form, rule, spoil(d, name, value), c, state, reset)
    saturated = (rule, name) in SATURATING and value == math.inf
    check_isolated(y, s, y_clean, s_clean, exact=form == "step", hidden_ok=saturated)


@pytest.mark.parametrize("form", ["chunked", "step"])
@pytest.mark.parametrize("rule", RULES)
def test_bad_initial_state_is_cut_by_the_reset(form, rule):
    d, c, state = make_case(rule, T)
    d, state = {k: v[:2] for k, v in d.items()}, tuple(s[:2] for s in state)
    reset = torch.zeros(2, T, dtype=torch.bool)
    reset[0, RESET] = True
    bad_state = (state[0].clone(), *state[1:])
    bad_state[0][0].view(-1)[3] = math.nan
    y_clean, _ = run(form, rule, d, c, state, reset)
    y, _ = run(form, rule, d, c, bad_state, reset)
    assert torch.isfinite(y[0, RESET:]).all()
    torch.testing.assert_close(y[0, RESET:], y_clean[0, RESET:])
    assert not torch.isfinite(y[0, :RESET]).all()
    torch.testing.assert_close(y[1], y_clean[1])


@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_mamba3_layer_with_a_bad_step(value):
    """The layer (no short conv): a bad input vector at t=100 spoils only [100, 110)."""
    m = build_mixer("mamba3", 32, d_state=16, head_dim=8)
    x = torch.randn(2, T, 32)
    reset = torch.zeros(2, T, dtype=torch.bool)
    reset[:, RESET] = True
    x_bad = x.clone()
    x_bad[0, BAD, 5] = value
    with torch.no_grad():
        y_clean, s_clean = m(x, reset=reset)
        y, s = m(x_bad, reset=reset)
    for part in (slice(0, BAD), slice(RESET, T)):
        assert torch.isfinite(y[0, part]).all()
        torch.testing.assert_close(y[0, part], y_clean[0, part])
    assert not torch.isfinite(y[0, BAD]).all()
    torch.testing.assert_close(y[1], y_clean[1])
    for key in s_clean.keys():
        torch.testing.assert_close(s[key], s_clean[key])


def test_chunked_scan_compiles_to_one_graph():
    """The finite fast path (a host read and a branch) stays out of ``torch.compile``'s trace:
    the chunked scan is one graph (``fullgraph=True`` raises on a break) and gives the eager
    result."""
    from recat_rl.ops.decay_scan import decay_scan_chunked

    torch._dynamo.reset()
    q, k, v = torch.randn(2, 9, 3, 4), torch.randn(2, 9, 3, 4), torch.randn(2, 9, 3, 5)
    log_a = -torch.rand(2, 9, 3)
    compiled = torch.compile(decay_scan_chunked, fullgraph=True, backend="eager")
    y, h = compiled(q, k, v, log_a, chunk_size=4)
    y_eager, h_eager = decay_scan_chunked(q, k, v, log_a, chunk_size=4)
    torch.testing.assert_close(y, y_eager)
    torch.testing.assert_close(h, h_eager)


def test_finite_check_reads_no_step_mask_on_a_clean_call():
    """A clean call is decided from per-tensor sums: no ``[B, T, H]`` mask is built, yet ``bad``
    is still there for a kernel that reads it (all False)."""
    from recat_rl.ops.nonfinite import FiniteInputs

    x = torch.randn(2, 5, 3, 4)
    fin = FiniteInputs((x,), None, None)
    assert fin.clean and fin._bad is None
    assert fin.inputs[0] is x
    assert fin.bad.shape == (2, 5, 3) and not fin.bad.any()


def test_huge_finite_inputs_are_finite():
    """Entries near the dtype's largest value are finite, and every one of them: ``all_finite``
    reads each tensor's extremes (a sum of them would overflow), so the call passes them
    through untouched, and one infinity or NaN among them is still found."""
    from recat_rl.ops.nonfinite import FiniteInputs, all_finite

    x = torch.full((1, 4, 1), 1e308, dtype=torch.float64)
    assert all_finite(x, -x)
    fin = FiniteInputs((x,), None, None)
    assert fin.clean and fin.inputs[0] is x
    for bad in (float("inf"), -float("inf"), float("nan")):
        y = x.clone()
        y[0, 2, 0] = bad
        assert not all_finite(x, y) and not all_finite(y)
    assert all_finite(torch.empty(0), x)  # an empty tensor has no bad entry
