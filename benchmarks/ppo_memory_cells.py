"""Memory cells in TorchRL PPO on POPGym memory tasks: the cell is the only variable.

Every (task, cell, seed) trains ``examples/ppo_memory_cells.py``'s agent (TorchRL ``Collector``,
``GAE`` in recurrent mode, ``ClipPPOLoss``; 16 envs x 128-step rollouts, 4 epochs of 4
minibatches, width 128, the memory shared by actor and critic) for ``--frames`` frames.
Cells: TorchRL's ``GRUModule(128)`` and ``LSTMModule(128)``, recat cells ``MemoryCell(rule,
128)`` with the library's defaults, a memoryless MLP, and ablations of the defaults (see
``VARIANTS``): ``mamba2_nostart`` and ``mamba3_nostart`` (no start token), ``mamba2_lm`` (the
Mamba-2 mixer's own language-model layout, ``d_state=128, head_dim=64, expand=2``: the cell's
defaults before they were sized for RL) and ``mamba3_narrow`` (Mamba-3 in the Mamba-2 cell's
layout at 128, 4 heads of 32 x 16 without expansion, against its default 16 heads of 16 x 16);
``<rule>_compiled`` (the collector's step compiled) and ``<rule>_chunk64`` (the chunked scans
in chunks of 64, the default before 32) measure speed options.

Per task and cell it reports the final return (mean return of the last 10% of training
episodes) of each seed, their mean with a 95% t-interval over seeds, the frames/s (median over
seeds) and its ratio to GRUModule's in the same run, the collection and update seconds (and
the update's seconds in GAE, ``gae_s``, for runs that recorded it); the learning curves go to
``ppo_memory_cells.png`` (mean over seeds of the episode return against frames, binned). Runs go round-robin over seeds (seed 0 of every cell, then seed 1 ...), two
processes at a time by default (``--workers``), one thread each, so that load hits every cell
alike. The JSON is rewritten after every run; a killed benchmark rerun with the same arguments
skips the runs already in it.

    python benchmarks/ppo_memory_cells.py                          # the committed result
    python benchmarks/ppo_memory_cells.py --tasks CountRecallEasy --cells gru,mamba2 --seeds 3
    python benchmarks/ppo_memory_cells.py --values rollout   # GAE's values from the rollout
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import math
import statistics
import sys
import time
from pathlib import Path

import torch

from _common import RESULTS, write_results
from recat_rl.workers import worker_pool

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import ppo_memory_cells as ppo

TASKS = ["CountRecallEasy", "RepeatFirstEasy", "RepeatPreviousEasy"]
CELLS = [
    "gru",
    "lstm",
    "mamba2",
    "mamba3",
    "mlp",
    "mamba2_nostart",
    "mamba3_nostart",
    "mamba3_narrow",
]
VARIANTS = {
    "mamba2_nostart": ("mamba2", dict(start_token=False)),
    "mamba3_nostart": ("mamba3", dict(start_token=False)),
    "mamba2_lm": ("mamba2", dict(d_state=128, head_dim=64, expand=2)),
    "mamba3_narrow": ("mamba3", dict(d_state=16, head_dim=32, expand=1)),
    **{
        f"{rule}_compiled": (rule, dict(compile_step=True))  # the collector's step compiled
        for rule in ("mamba2", "mamba3", "gated_deltanet", "gated_deltanet2")
    },
    **{
        f"{rule}_chunk64": (rule, dict(chunk_size=64))  # the scans' chunk before it was 32
        for rule in ("mamba2", "mamba3", "gated_deltanet", "gated_deltanet2")
    },
}
"""Ablations: name -> (rule, the cell options that differ from the library's defaults)"""


def run_one(task: str, cell: str, seed: int, frames: int, values: str = "gae") -> dict:
    """One training run in a worker process (one thread); ``values``: ``PPOConfig.values``."""
    torch.set_num_threads(1)
    config, kind = dataclasses.replace(ppo.POPGYM, values=values), cell
    if cell in VARIANTS:
        kind, options = VARIANTS[cell]
        config = dataclasses.replace(config, cell_options=options)
    r = ppo.train(kind, frames, seed, task, config)
    r["cell"] = cell
    r["curve"] = binned_curve(r["curve"], frames)  # thousands of episodes: keep the bins
    return r


def t_interval(values: list[float]) -> list[float]:
    """The 95% t-interval of the mean of ``values`` (a point for one value)."""
    from scipy import stats

    m = statistics.fmean(values)
    if len(values) < 2:
        return [m, m]
    half = stats.t.ppf(0.975, len(values) - 1) * statistics.stdev(values) / math.sqrt(len(values))
    return [m - half, m + half]


def summarize(runs: list[dict]) -> list[dict]:
    """One row per (task, cell): returns, interval, frames/s and the ratio to GRU's."""
    rows, med = [], statistics.median
    for task in dict.fromkeys(r["task"] for r in runs):
        of_task = [r for r in runs if r["task"] == task]
        gru = [r["frames_per_s"] for r in of_task if r["cell"] == "gru"]
        for cell in dict.fromkeys(r["cell"] for r in of_task):
            rs = sorted((r for r in of_task if r["cell"] == cell), key=lambda r: r["seed"])
            finals = [r["final_return"] for r in rs]
            fps = med(r["frames_per_s"] for r in rs)
            rows.append(
                dict(
                    task=task,
                    cell=cell,
                    params=rs[0]["params"],
                    seeds=[r["seed"] for r in rs],
                    final_return=finals,
                    final_return_mean=statistics.fmean(finals),
                    final_return_interval=t_interval(finals),
                    frames_per_s=[r["frames_per_s"] for r in rs],
                    frames_per_s_median=fps,
                    frames_per_s_vs_gru=fps / med(gru) if gru else None,
                    collect_s_median=med(r["collect_s"] for r in rs),
                    update_s_median=med(r["update_s"] for r in rs),
                    gae_s_median=med(r["gae_s"] for r in rs)
                    if all("gae_s" in r for r in rs)
                    else None,
                )
            )
    return rows


BINS = 40
"""the learning curve of a run is kept as the mean episode return in each of BINS frame bins"""


def binned_curve(curve: list, frames: int) -> list[float | None]:
    """Mean episode return per frame bin (``None`` for a bin no episode ended in) of a run's
    ``(frames, return)`` pairs; a curve binned already is returned as it is."""
    if len(curve) == BINS and not any(isinstance(p, list) for p in curve):
        return curve
    sums, counts = [0.0] * BINS, [0] * BINS
    for at, ret in curve:
        b = min(BINS - 1, int(at * BINS / frames))
        sums[b] += ret
        counts[b] += 1
    return [s / c if c else None for s, c in zip(sums, counts, strict=True)]


def plot(runs: list[dict], frames: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in runs))
    cells = list(dict.fromkeys(r["cell"] for r in runs))
    colors = {c: plt.cm.tab10(i % 10) for i, c in enumerate(cells)}  # one colour per cell
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.6), squeeze=False)
    x = [(i + 0.5) * frames / BINS for i in range(BINS)]
    for ax, task in zip(axes[0], tasks, strict=True):
        for cell in cells:
            curves = [r["curve"] for r in runs if r["task"] == task and r["cell"] == cell]
            if not curves:
                continue
            mean = []
            for i in range(BINS):
                vals = [c[i] for c in curves if c[i] is not None]
                mean.append(statistics.fmean(vals) if vals else math.nan)
            ax.plot(x, mean, color=colors[cell], label=f"{cell} ({len(curves)} seeds)")
        ax.set_title(task)
        ax.set_xlabel("frames")
        ax.set_ylabel("episode return")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)
    plt.close(fig)


def payload(args, runs: list[dict], started: float, earlier_s: float) -> dict:
    return dict(
        command="python benchmarks/ppo_memory_cells.py " + " ".join(sys.argv[1:]),
        setting=dict(
            dataclasses.asdict(dataclasses.replace(ppo.POPGYM, values=args.values)),
            frames=args.frames,
            final_return="mean return of the last 10% of training episodes",
            returns="POPGym episode returns lie in [-1, 1]",
        ),
        tasks=args.tasks,
        cells=args.cells,
        seeds=args.seeds,
        wall_s=earlier_s + time.perf_counter() - started,
        summary=summarize(runs),
        runs=runs,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", type=lambda s: s.split(","), default=TASKS)
    p.add_argument("--cells", type=lambda s: s.split(","), default=CELLS)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--frames", type=int, default=150_000)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--name", default="ppo_memory_cells", help="results file stem")
    p.add_argument(
        "--values",
        choices=["gae", "rollout"],
        default="gae",
        help="where GAE's values come from, for every cell alike (PPOConfig.values)",
    )
    args = p.parse_args()
    if args.seeds < 3:
        p.error(f"--seeds: intervals and medians need at least 3 seeds, got {args.seeds}")
    if "gru" not in args.cells:
        p.error("--cells: the GRUModule baseline 'gru' must run in the same benchmark")
    path = RESULTS / f"{args.name}.json"
    runs, earlier_s = [], 0.0
    if path.exists():  # resume: keep the finished runs of the same setting
        import json

        old = json.loads(path.read_text())
        setting = old.get("setting", {})
        if setting.get("frames") == args.frames and setting.get("values", "gae") == args.values:
            runs = [r for r in old["runs"] if r["task"] in args.tasks and r["cell"] in args.cells]
            for r in runs:
                r["curve"] = binned_curve(r["curve"], args.frames)
            earlier_s = old.get("wall_s", 0.0)  # the interrupted runs' wall time
    done = {(r["task"], r["cell"], r["seed"]) for r in runs}
    todo = [
        (task, cell, seed)
        for seed in range(args.seeds)  # round-robin: load bursts hit every cell alike
        for task in args.tasks
        for cell in args.cells
        if (task, cell, seed) not in done
    ]
    print(f"{len(done)} runs already in {path.name}, {len(todo)} to go", flush=True)
    started = time.perf_counter()
    with worker_pool(args.workers) as pool:
        futures = {pool.submit(run_one, *job, args.frames, args.values): job for job in todo}
        for i, fut in enumerate(concurrent.futures.as_completed(futures), 1):
            r = fut.result()
            runs.append(r)
            print(
                f"[{i}/{len(todo)}] {r['task']:<20}{r['cell']:<17}seed {r['seed']}  "
                f"return {r['final_return']:+.3f}  {r['frames_per_s']:6.0f} frames/s",
                flush=True,
            )
            write_results(args.name, payload(args, runs, started, earlier_s))
    data = payload(args, runs, started, earlier_s)
    write_results(args.name, data)
    plot(runs, args.frames, RESULTS / f"{args.name}.png")
    print(
        f"\n{'task':<20}{'cell':<17}{'params':>8}{'final return (95% CI)':>28}"
        f"{'frames/s':>10}{'vs GRU':>8}"
    )
    for row in data["summary"]:
        lo, hi = row["final_return_interval"]
        vs = row["frames_per_s_vs_gru"]
        print(
            f"{row['task']:<20}{row['cell']:<17}{row['params']:>8,}"
            f"{row['final_return_mean']:>+10.3f} [{lo:+.3f}, {hi:+.3f}]"
            f"{row['frames_per_s_median']:>10.0f}{vs:>8.2f}"
        )
    print(f"wrote {path} and {path.with_suffix('.png').name}")


if __name__ == "__main__":
    main()
