"""The PPO example trains a memory cell to solve cue recall, where a memoryless actor cannot."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from ppo_memory_cells import build_cell, train
from recat_rl.nn import count_parameters


def test_cells_are_built_at_matched_parameter_counts():
    budget = count_parameters(build_cell("lstm", 32))
    for kind in ("gru", "mamba2", "mamba3", "gated_deltanet", "gated_deltanet2", "attention"):
        assert abs(count_parameters(build_cell(kind, 32)) / budget - 1) < 0.05, kind


@pytest.mark.parametrize("cell,solved", [("mamba2", True), ("mlp", False)])
def test_memory_solves_cue_recall_and_mlp_cannot(cell, solved):
    result = train(cell, frames=4800, seed=0)
    if solved:
        assert result["greedy_return"] >= 0.9
    else:  # a memoryless policy cannot beat guessing (0.5) by more than sampling noise
        assert result["greedy_return"] <= 0.62
    assert result["frames"] == 5120 and result["frames_per_s"] > 0  # 8 batches of 16 x 40
