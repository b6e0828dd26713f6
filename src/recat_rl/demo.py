"""``recat-rl demo``: the whole story on the counting task, on a CPU, with no downloads.

The study of :mod:`recat_rl.study` with two methods on one task:

1. collect ``demos`` expert demonstrations of ``count`` (``recat-rl collect``);
2. train the ReCAT policy and the same policy without memory (``recat-rl train``);
3. evaluate both on held-out starts (``recat-rl eval``: seeds from 10_000 on, the demos use
   0 ..), and print the paper-style stage-wise comparison.

Everything lands under ``--out`` (default ``runs/demo``): ``count/demos/``, ``count/recat/``
and ``count/no_memory/`` (runs with checkpoints and ``eval/``), ``table.md`` and
``table.json`` (success rates, stage counts and the wall time of every stage). Rerunning
continues where it stopped.

``recat-rl bench demo`` runs the same and also writes ``benchmarks/results/demo.json``.
"""

from __future__ import annotations

from pathlib import Path

import tyro

from recat_rl.study import StudyConfig, run_study
from recat_rl.training.checkpoint import write_json_atomic

DEMO = StudyConfig(
    out="runs/demo",
    tasks=("count",),
    methods=("recat", "no_memory"),
    demos=40,
    steps=600,
    episodes=10,
)


def _cli(argv: list[str] | None, prog: str) -> StudyConfig:
    return tyro.cli(StudyConfig, default=DEMO, args=argv, prog=prog, description=__doc__)


def main(argv: list[str] | None = None) -> int:
    run_study(_cli(argv, "recat-rl demo"))  # input errors: one line, from recat_rl.cli
    return 0


def bench(argv: list[str] | None = None) -> int:
    """``recat-rl bench demo``: the demo, recorded to ``benchmarks/results/demo.json``."""
    result = run_study(_cli(argv, "recat-rl bench demo"))
    keep = {k: result[k] for k in ("config", "success", "wall_time", "aggregated")}
    keep["success_ci"] = {
        m: {t: b["success_ci"] for t, b in a["tasks"].items()}
        for m, a in result["aggregated"].items()
    }
    path = Path("benchmarks/results")
    path.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path / "demo.json", keep)
    return 0
