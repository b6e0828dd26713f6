"""Shared test helpers."""

from __future__ import annotations

import pytest
import torch


def rel_rms(a: torch.Tensor, b: torch.Tensor) -> float:
    """Relative RMS error ``||a - b|| / ||b||`` (0 when both are 0)."""
    num = (a - b).double().pow(2).mean().sqrt()
    den = b.double().pow(2).mean().sqrt().clamp_min(1e-12)
    return float(num / den)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def pytest_configure(config):
    # the tests run small tensors, where intra-op threads cost more than they give (and two
    # xdist workers share two cores): one torch thread per test process
    torch.set_num_threads(1)
