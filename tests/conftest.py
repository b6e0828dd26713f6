"""Shared test helpers."""

from __future__ import annotations

import pytest
import torch

import recat_rl.baselines  # noqa: F401  (registers the baselines, as training and the CLI do)


def rel_rms(a: torch.Tensor, b: torch.Tensor) -> float:
    """Relative RMS error ``||a - b|| / ||b||`` (0 when both are 0)."""
    num = (a - b).double().pow(2).mean().sqrt()
    den = b.double().pow(2).mean().sqrt().clamp_min(1e-12)
    return float(num / den)


def zero_rows(state, rows: torch.Tensor):
    """``state`` (a tensor, a tuple of tensors or a TensorDict) with the rows where ``rows`` is
    True reset to the fresh (zero) state: what a reset does before a step."""
    if isinstance(state, torch.Tensor):
        return torch.where(rows.view(-1, *[1] * (state.dim() - 1)), 0, state)
    if isinstance(state, tuple):
        return type(state)(*(zero_rows(s, rows) for s in state))
    return state.apply(lambda s: zero_rows(s, rows))


def step_loop(step, xs, state, reset):
    """Run ``step(x_t, state) -> (y_t, state)`` over the time axis of every tensor in ``xs``
    (a tensor or a dict of tensors ``[B, T, ...]``), resetting rows where ``reset [B, T]``."""
    T = next(iter(xs.values())).shape[1] if isinstance(xs, dict) else xs.shape[1]
    ys = []
    for t in range(T):
        if reset is not None:
            state = zero_rows(state, reset[:, t])
        x_t = {k: v[:, t] for k, v in xs.items()} if isinstance(xs, dict) else xs[:, t]
        y, state = step(x_t, state)
        ys.append(y)
    return torch.stack(ys, 1), state


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def pytest_configure(config):
    # the tests run small tensors, where intra-op threads cost more than they give (and two
    # xdist workers share two cores): one torch thread per test process
    torch.set_num_threads(1)
