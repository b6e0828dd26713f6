"""``benchmarks/ablation_seeds.py`` pools the ablations of several training seeds: counts over
all rollouts with their Wilson interval, per-seed rates beside them, and it refuses two files
of one seed."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import _common
import ablation_seeds
from recat_rl.evaluation.metrics import wilson_interval


def write_ablation(folder: Path, stem: str, seed: int, successes: dict[str, int]) -> None:
    aggregated = {
        m: {"tasks": {"count": {"successes": k, "episodes": 20, "success_rate": k / 20,
                                "success_ci": list(wilson_interval(k, 20))}}}
        for m, k in successes.items()
    }  # fmt: skip
    payload = {"config": {"seed": seed}, "aggregated": aggregated}
    (folder / f"{stem}.json").write_text(json.dumps(payload))


@pytest.fixture
def results(tmp_path, monkeypatch):
    monkeypatch.setattr(_common, "RESULTS", tmp_path)
    monkeypatch.setattr(ablation_seeds, "RESULTS", tmp_path)
    return tmp_path


def test_seeds_are_pooled_over_all_rollouts(results, monkeypatch, capsys):
    write_ablation(results, "ablations", 0, {"recat": 19, "attention_only": 8, "depth2": 17})
    write_ablation(results, "ablations_seed1", 1, {"recat": 17, "attention_only": 6, "depth2": 18})
    monkeypatch.setattr(sys, "argv", ["ablation_seeds.py"])
    ablation_seeds.main()
    out = json.loads((results / "ablation_seeds.json").read_text())
    assert out["seeds"] == [0, 1]
    recat, attention = out["pooled"]["recat"], out["pooled"]["attention_only"]
    assert (recat["successes"], recat["episodes"]) == (36, 40)
    assert recat["success_ci"] == pytest.approx(wilson_interval(36, 40))
    assert (recat["min_rate"], recat["max_rate"]) == (0.85, 0.95)
    assert attention["disjoint_from_recat"] and not out["pooled"]["depth2"]["disjoint_from_recat"]
    assert not recat["disjoint_from_recat"]
    assert "attention_only" in capsys.readouterr().out


def test_two_files_of_one_seed_are_refused(results, monkeypatch):
    write_ablation(results, "ablations", 0, {"recat": 19})
    write_ablation(results, "copy", 0, {"recat": 19})
    monkeypatch.setattr(sys, "argv", ["ablation_seeds.py", "--files", "ablations", "copy"])
    with pytest.raises(SystemExit, match="two files hold the same training seed"):
        ablation_seeds.main()
    monkeypatch.setattr(sys, "argv", ["ablation_seeds.py", "--files", "ablations", "missing"])
    with pytest.raises(SystemExit, match="missing.json not found"):
        ablation_seeds.main()
