"""Fault injection (issue 19): ``collect`` and ``train`` killed with SIGKILL at random points
and resumed, truncated / deleted / garbage files, readers while ``collect`` appends. The cases
are those of ``benchmarks/faults.py`` at its quick sizes; every outcome must be ``"ok"``."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import faults


def test_every_fault_is_survived_or_refused_by_name(tmp_path):
    results = faults.run_all(tmp_path, faults.QUICK, seed=0)
    failed = [r for r in results if r["outcome"] != "ok"]
    assert not failed, failed
    kinds = {r["case"] for r in results}
    assert kinds == {"kill_collect", "kill_train", "damage", "concurrent_readers"}
    kills = next(r for r in results if r["case"] == "kill_collect")["detail"]["delays_s"]
    assert any(d is not None for d in kills)  # at least one collect really was killed
