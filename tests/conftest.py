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
    # two xdist workers on two cores: one torch thread each, no oversubscription
    import os

    if os.environ.get("PYTEST_XDIST_WORKER"):
        torch.set_num_threads(1)
