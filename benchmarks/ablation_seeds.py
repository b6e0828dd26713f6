"""The paper's ablations over training seeds: ``recat-rl bench ablations`` results pooled.

Each seed's run is ``recat-rl bench ablations --quick --seed s --name <stem>`` (seed 0 is the
default run, ``ablations.json``); a seed changes the demonstrations (reset seeds from ``s`` on;
the evaluation rollouts stay on seeds 10,000 on, disjoint from every seed's demonstrations) and
the training seed of every method. This reads those results files, it trains nothing. Writes
``benchmarks/results/ablation_seeds.json``: per method and seed the successes, rate and 95%
Wilson interval; over seeds the pooled successes of all rollouts with their Wilson interval
(the rollouts of one seed share a policy, so the pooled interval is narrower than the spread
over seeds would justify: read it with the per-seed rates beside it), the mean, min and max
rate, and whether the pooled interval is disjoint from ReCAT's.

    python benchmarks/ablation_seeds.py                        # ablations + ablations_seed1
    python benchmarks/ablation_seeds.py --files ablations ablations_seed1 ablations_seed2
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

from _common import RESULTS, write_results
from recat_rl.evaluation.metrics import wilson_interval

TASK = "count"  # the quick ablations' one task


def seed_rows(stem: str) -> tuple[int, dict]:
    """The training seed of ``benchmarks/results/<stem>.json`` and its per-method results."""
    path = RESULTS / f"{stem}.json"
    if not path.exists():
        raise SystemExit(f"--files: {path} not found; run recat-rl bench ablations --name {stem}")
    result = json.loads(path.read_text())
    methods = {}
    for method, agg in result["aggregated"].items():
        block = agg["tasks"][TASK]
        methods[method] = {
            k: block[k] for k in ("successes", "episodes", "success_rate", "success_ci")
        }
    return result["config"]["seed"], methods


def pooled(per_seed: dict[int, dict], method: str) -> dict:
    blocks = [rows[method] for rows in per_seed.values()]
    k, n = sum(b["successes"] for b in blocks), sum(b["episodes"] for b in blocks)
    rates = [b["success_rate"] for b in blocks]
    return dict(
        successes=k,
        episodes=n,
        success_rate=k / n,
        success_ci=list(wilson_interval(k, n)),
        mean_rate=statistics.fmean(rates),
        min_rate=min(rates),
        max_rate=max(rates),
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--files", nargs="+", default=["ablations", "ablations_seed1"])
    args = p.parse_args()
    per_seed = dict(seed_rows(stem) for stem in args.files)
    if len(per_seed) != len(args.files):
        raise SystemExit(f"--files: two files hold the same training seed: {args.files}")
    methods = [m for m in next(iter(per_seed.values())) if all(m in r for r in per_seed.values())]
    over = {m: pooled(per_seed, m) for m in methods}
    lo_r, hi_r = over["recat"]["success_ci"]
    for m, row in over.items():
        lo, hi = row["success_ci"]
        row["disjoint_from_recat"] = m != "recat" and (hi < lo_r or lo > hi_r)
    path = write_results(
        "ablation_seeds",
        dict(
            command="python benchmarks/ablation_seeds.py " + " ".join(sys.argv[1:]),
            files=[f"{stem}.json" for stem in args.files],
            task=TASK,
            seeds=list(per_seed),
            per_seed={str(s): rows for s, rows in per_seed.items()},
            pooled=over,
        ),
    )
    seeds = list(per_seed)
    head = "".join(f"{f'seed {s}':>9}" for s in seeds)
    print(f"{'method':<22}{head}{'pooled [95% Wilson]':>26}{'disjoint':>10}")
    for m in methods:
        rates = "".join(f"{per_seed[s][m]['success_rate']:>9.0%}" for s in seeds)
        row = over[m]
        lo, hi = row["success_ci"]
        interval = f"{row['success_rate']:.1%} [{lo:.1%}, {hi:.1%}]"
        print(f"{m:<22}{rates}{interval:>26}{row['disjoint_from_recat']!s:>10}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
