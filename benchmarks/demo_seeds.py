"""The demo's spread over seeds: ``recat-rl demo`` with ``--seed s`` for several seeds.

Each seed changes the demonstrations (reset seeds from ``s`` on; the evaluation seeds stay
10,000 on, disjoint) and the training seed of both policies; everything else is the demo's
defaults. Each run lands in ``runs/demo_seed<s>`` and resumes where it stopped. Writes
``benchmarks/results/demo_seeds.json``: per seed and method the successes, rate and 95% Wilson
interval and whether ReCAT's and the memoryless policy's intervals are disjoint; over seeds the
mean, min and max rate per method; the wall time of each run (which measures the machine's load
too: the training step count is fixed, so the success rates do not depend on it).

    python benchmarks/demo_seeds.py                 # seeds 0, 1, 2
    python benchmarks/demo_seeds.py --seeds 3 4
    python benchmarks/demo_seeds.py --seeds 1 2 --name demo_seeds_k16   # beside the first file

``--name NAME`` writes ``benchmarks/results/NAME.json`` and runs in ``runs/NAME_seed<s>``
(the default name keeps ``runs/demo_seed<s>``), so that a rerun on other code keeps the
earlier file and folders.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from _common import write_results
from recat_rl.demo import main as demo


def seed_row(seed: int, table: dict) -> dict:
    """The per-method results of one seed's ``table.json``."""
    methods = {}
    for method, agg in table["aggregated"].items():
        block = agg["tasks"]["count"]
        methods[method] = dict(
            successes=block["successes"],
            episodes=block["episodes"],
            success_rate=block["success_rate"],
            success_ci=block["success_ci"],
        )
    recat, none = methods["recat"]["success_ci"], methods["no_memory"]["success_ci"]
    return dict(
        seed=seed,
        methods=methods,
        intervals_disjoint=recat[0] > none[1] or none[0] > recat[1],
        demonstration_seeds=table["seeds"]["count"]["demonstration"],
        evaluation_seeds=table["seeds"]["count"]["evaluation"],
        wall_s=table["wall_time"]["total_s"],
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--name", default="demo_seeds", help="results file stem (and run folders)")
    args = p.parse_args()
    folder = "demo_seed" if args.name == "demo_seeds" else f"{args.name}_seed"
    rows = []
    for seed in args.seeds:
        out = Path(f"runs/{folder}{seed}")
        demo(["--seed", str(seed), "--out", str(out)])
        rows.append(seed_row(seed, json.loads((out / "table.json").read_text())))
        over = {m: [r["methods"][m]["success_rate"] for r in rows] for m in rows[0]["methods"]}
        seeds = " ".join(map(str, args.seeds))
        path = write_results(
            args.name,
            dict(
                command=f"python benchmarks/demo_seeds.py --seeds {seeds} --name {args.name}",
                seeds=[r["seed"] for r in rows],
                per_seed=rows,
                over_seeds={
                    m: dict(mean=statistics.fmean(v), min=min(v), max=max(v))
                    for m, v in over.items()
                },
            ),
        )
    print(f"{'seed':>5}{'recat':>22}{'no_memory':>22}{'disjoint':>10}{'wall s':>8}")
    for r in rows:
        cells = []
        for m in ("recat", "no_memory"):
            b = r["methods"][m]
            lo, hi = b["success_ci"]
            cells.append(f"{b['success_rate']:>6.0%} [{lo:.1%}, {hi:.1%}]")
        print(
            f"{r['seed']:>5}{cells[0]:>22}{cells[1]:>22}{r['intervals_disjoint']!s:>10}"
            f"{r['wall_s']:>8.0f}"
        )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
