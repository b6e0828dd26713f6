"""``MemoryCell(compile_step=True)``: the mixer's step through ``torch.compile`` (inductor, one
graph) gives the eager step's outputs, states and gradients; copies and pickles drop the
compiled function and compile again; off by default."""

from __future__ import annotations

import copy
import pickle

import pytest
import torch
from tensordict import TensorDict

from recat_rl.modules import MemoryCell

WIDTH, ROWS, STEPS = 32, 2, 6
OPTIONS = {
    "mamba2": dict(d_state=8, head_dim=16),
    "mamba3": dict(d_state=8, head_dim=16),
    "gated_deltanet": {},
    "gated_deltanet2": {},
    "attention": dict(num_heads=2, max_context=4),  # the cache wraps around after 4 steps
}


def cell_of(rule: str, **kwargs) -> MemoryCell:
    torch.manual_seed(0)
    cell = MemoryCell(rule, WIDTH, in_key="x", out_key="y", state_key_prefix=("mem",),
                      **OPTIONS[rule], **kwargs)  # fmt: skip
    for p in cell.parameters():  # a start token and gates away from their zero init
        p.data.add_(0.1 * torch.randn_like(p))
    return cell


def steps(cell: MemoryCell) -> tuple[torch.Tensor, TensorDict]:
    """``STEPS`` sequential steps of ``ROWS`` rows (row 1 restarts at step 3); the outputs and
    the last step's ``"next"`` state."""
    g = torch.Generator().manual_seed(1)
    td = TensorDict({"is_init": torch.ones(ROWS, 1, dtype=torch.bool)}, [ROWS])
    ys = []
    for t in range(STEPS):
        td["x"] = torch.randn(ROWS, WIDTH, generator=g)
        cell(td)
        ys.append(td["y"])
        td = td["next"].clone()
        td["is_init"] = torch.tensor([[False], [t == 2]])
    return torch.stack(ys), td


@pytest.mark.parametrize("rule", list(OPTIONS))
def test_the_compiled_step_gives_the_eager_outputs_and_states(rule):
    cell = cell_of(rule)
    assert not cell.compile_step  # off by default
    with torch.no_grad():
        eager = steps(cell)
        cell.compile_step = True
        compiled = steps(cell)
    assert "_compiled_step" in cell.__dict__  # the compiled path ran
    torch.testing.assert_close(compiled[0], eager[0], rtol=1e-5, atol=1e-5)
    for key, value in eager[1].items(include_nested=True, leaves_only=True):
        torch.testing.assert_close(compiled[1][key], value, rtol=1e-5, atol=1e-5, msg=str(key))


def test_the_compiled_step_gives_the_eager_gradients():
    cell = cell_of("mamba2")
    grads = []
    for compiled in (False, True):
        cell.zero_grad()
        cell.compile_step = compiled
        steps(cell)[0].square().sum().backward()
        grads.append({n: p.grad.clone() for n, p in cell.named_parameters()})
    assert "_compiled_step" in cell.__dict__  # the second pass ran compiled
    for name, grad in grads[0].items():
        torch.testing.assert_close(grads[1][name], grad, rtol=1e-4, atol=1e-5, msg=name)


def test_copies_and_pickles_leave_the_compiled_function_behind():
    cell = cell_of("gated_deltanet", compile_step=True)
    with torch.no_grad():
        expected = steps(cell)[0]
        for twin in (copy.deepcopy(cell), pickle.loads(pickle.dumps(cell))):
            assert twin.compile_step and "_compiled_step" not in twin.__dict__
            torch.testing.assert_close(steps(twin)[0], expected)
            assert "_compiled_step" in twin.__dict__  # compiled again on first use
