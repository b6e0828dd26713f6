"""``recat-rl demo``: the whole story on the counting task, on a CPU, with no downloads.

The study of :mod:`recat_rl.study` with two methods on one task:

1. collect ``demos`` expert demonstrations of ``count`` (``recat-rl collect``), three scoops
   then the scoop put down (:data:`~recat_rl.study.COUNT_INSTRUCTION`, the quick table's
   count too), at 5 Hz, each from its own scene (a nominal layout with up to 3 cm of jitter per
   object and on the arm's start, drawn from the episode's seed);
2. train the ReCAT policy and the same policy without memory (``recat-rl train``);
3. evaluate both on ``episodes`` held-out starts (``recat-rl eval``: reset seeds from 10_000
   on; the demonstrations use seeds from 0, so no rollout starts where a demonstration did),
   each policy executing every sampled chunk whole (k = 16 actions, see :data:`DEMO`), and
   print the paper-style stage-wise comparison.

Everything lands under ``--out`` (default ``runs/demo``): ``count/demos/``, ``count/recat/``
and ``count/no_memory/`` (runs with checkpoints and ``eval/``), ``table.md`` and
``table.json`` (success rates, stage counts, seeds and the wall time of every stage).
Rerunning continues where it stopped.

``recat-rl bench demo`` runs the same and also writes ``benchmarks/results/demo.json``
(:func:`bench`).
"""

from __future__ import annotations

import resource
from pathlib import Path

import tyro

from recat_rl.files import write_json_atomic
from recat_rl.logs import machine
from recat_rl.study import COUNT_INSTRUCTION, StudyConfig, run_study

DEMO = StudyConfig(
    out="runs/demo",
    tasks=("count",),
    methods=("recat", "no_memory"),
    demos=40,
    instructions={"count": (COUNT_INSTRUCTION,)},
    steps=4000,
    decoder_steps=32,
    episodes=20,
    threads=1,
    train_workers=2,
    execute=16,
)
"""The demo's study. Every method executes the whole sampled chunk (``execute=16``: K = 16
actions, 3.2 s at 5 Hz; the memory advances at every step) instead of the paper's k = 4 (0.8 s
at 5 Hz), chosen on validation starts (``benchmarks/execute_horizon.py``,
``benchmarks/results/execute_horizon.json``): at k = 4 the demo's policies hesitated over the
pad with the scoop in hand until the episode ran out (ReCAT 32/40, 5 rollouts out of time); at
k = 16 ReCAT put it down every time (40/40) and the memoryless policy still miscounted (9/40).
The quick table executes whole chunks on count and timer and keeps k = 4 on recall
(``StudyConfig.execute_by_task``): each task's best for ReCAT on validation starts (recall lost
with k = 16, ``execute_horizon_quick.json``).
``steps=4000``: the two-scoop task's 3,000 steps left ReCAT short of 80% on three scoops in an
exploratory run (it stopped early; its output was not committed)."""


def _cli(argv: list[str] | None, prog: str) -> StudyConfig:
    return tyro.cli(StudyConfig, default=DEMO, args=argv, prog=prog, description=__doc__)


def main(argv: list[str] | None = None) -> int:
    run_study(_cli(argv, "recat-rl demo"))  # input errors: one line, from recat_rl.cli
    return 0


def bench(argv: list[str] | None = None) -> int:
    """``recat-rl bench demo``: the demo, recorded to ``benchmarks/results/demo.json``: the
    config, the demonstration and evaluation seeds, per method the rollouts, successes and
    success rate with its Wilson interval, the stage table (the share of rollouts per stage,
    e.g. 1 / 2 / 3+ scoops), the peak memory (per method in evaluation, and the peak resident
    set of this process and of its largest child process, a training or an env worker),
    the wall time of every stage and in total, and the machine and code commit it ran on."""
    result = run_study(_cli(argv, "recat-rl bench demo"))
    methods = {}
    for method, agg in result["aggregated"].items():
        methods[method] = {
            task: {
                k: block[k]
                for k in ("episodes", "successes", "success_rate", "success_ci", "stages")
            }
            for task, block in agg["tasks"].items()
        }
        methods[method]["peak_memory"] = agg["peak_memory"]
    keep = {k: result[k] for k in ("config", "seeds", "success", "wall_time", "aggregated")}
    peak = {
        "this_process_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "largest_child_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
    }
    path = Path("benchmarks/results")
    path.mkdir(parents=True, exist_ok=True)
    record = {"machine": machine(), **keep, "methods": methods, "peak_rss": peak}
    write_json_atomic(path / "demo.json", record)
    return 0
