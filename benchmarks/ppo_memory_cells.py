"""PPO on the cue-recall POMDP with every memory cell at matched parameter counts.

Trains TorchRL's LSTM and GRU, each recat cell, and a memoryless MLP for the same frames and
seeds (``examples/ppo_memory_cells.py``), then writes
``benchmarks/results/ppo_memory_cells.json`` (cell, params, greedy return and frames/s per
seed, their medians, and each cell's frames/s as a ratio to GRU's) and prints a table. The
memoryless optimum is ``1 / num_cues``; memory reaches 1.

frames/s is the median over ``--seeds`` repeats (at least 3) per cell. The repeats run
round-robin (seed 0 of every cell, then seed 1, ...), so that a burst of load on a shared
machine hits every cell alike instead of one cell's runs.

    python benchmarks/ppo_memory_cells.py                 # 3 seeds x 20k frames
    python benchmarks/ppo_memory_cells.py --seeds 5 --frames 40000
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

from _common import write_results

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from ppo_memory_cells import CELLS, train


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20_000)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--cells", default=",".join(CELLS))
    args = p.parse_args()
    if args.seeds < 3:
        p.error(f"--seeds: frames/s is a median of at least 3 repeats, got {args.seeds}")
    torch.set_num_threads(1)
    cells = args.cells.split(",")
    runs = {cell: [] for cell in cells}
    for seed in range(args.seeds):  # round-robin: load bursts hit every cell alike
        for cell in cells:
            r = train(cell, args.frames, seed)
            runs[cell].append(r)
            print(f"seed {seed} {cell:<16}{r['frames_per_s']:>8.0f} frames/s", flush=True)
        path = write_results("ppo_memory_cells", results(args, runs, seed + 1))
    print(
        f"{'cell':<16}{'params':>8}{'greedy return (median)':>24}{'per seed':>20}"
        f"{'frames/s':>10}{'vs GRU':>8}"
    )
    for row in results(args, runs, args.seeds)["summary"]:
        per_seed = " ".join(f"{g:.2f}" for g in row["greedy_return"])
        vs = row["frames_per_s_vs_gru"]
        print(
            f"{row['cell']:<16}{row['params']:>8,}{row['greedy_return_median']:>24.2f}"
            f"{per_seed:>20}{row['frames_per_s_median']:>10.0f}"
            + (f"{vs:>8.2f}" if vs is not None else "")
        )
    print(f"wrote {path}")


def results(args, runs: dict[str, list[dict]], repeats_done: int) -> dict:
    """The JSON payload after ``repeats_done`` round-robin repeats (written after each one, so
    that an interrupted run keeps its finished repeats)."""
    med = statistics.median
    gru = med(r["frames_per_s"] for r in runs["gru"]) if runs.get("gru") else None
    summary = []
    for cell, rs in runs.items():
        fps = med(r["frames_per_s"] for r in rs)
        summary.append(
            dict(
                cell=cell,
                params=rs[0]["params"],
                greedy_return_median=med(r["greedy_return"] for r in rs),
                greedy_return=[r["greedy_return"] for r in rs],
                frames_per_s=[r["frames_per_s"] for r in rs],
                frames_per_s_median=fps,
                frames_per_s_vs_gru=None if gru is None else fps / gru,
            )
        )
    return {
        "task": "CueRecallEnv(num_cues=2, length 6-10)",
        "memoryless_optimum": 0.5,
        "frames": args.frames,
        "seeds": args.seeds,
        "repeats_done": repeats_done,
        "summary": summary,
        "runs": [r for rs in runs.values() for r in rs],
    }


if __name__ == "__main__":
    main()
