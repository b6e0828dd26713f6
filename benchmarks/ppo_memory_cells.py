"""PPO on the cue-recall POMDP with every memory cell at matched parameter counts.

Trains TorchRL's LSTM and GRU, each recat cell, and a memoryless MLP for the same frames and
seeds (``examples/ppo_memory_cells.py``), then writes
``benchmarks/results/ppo_memory_cells.json`` (cell, params, greedy return, frames/s per seed,
and medians) and prints a table. The memoryless optimum is ``1 / num_cues``; memory reaches 1.

    python benchmarks/ppo_memory_cells.py                 # 2 seeds x 20k frames (~15 min)
    python benchmarks/ppo_memory_cells.py --seeds 3 --frames 40000
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

from _common import write_results

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from ppo_memory_cells import train

CELLS = ["mlp", "lstm", "gru", "mamba2", "mamba3", "gated_deltanet", "gated_deltanet2", "attention"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20_000)
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--cells", default=",".join(CELLS))
    args = p.parse_args()
    torch.set_num_threads(1)
    runs, summary = [], []
    print(
        f"{'cell':<16}{'params':>8}{'greedy return (median)':>24}{'per seed':>20}{'frames/s':>10}"
    )
    for cell in args.cells.split(","):
        rs = [train(cell, args.frames, seed) for seed in range(args.seeds)]
        runs += rs
        row = dict(
            cell=cell,
            params=rs[0]["params"],
            greedy_return_median=statistics.median(r["greedy_return"] for r in rs),
            greedy_return=[r["greedy_return"] for r in rs],
            frames_per_s_median=statistics.median(r["frames_per_s"] for r in rs),
        )
        summary.append(row)
        per_seed = " ".join(f"{g:.2f}" for g in row["greedy_return"])
        print(
            f"{cell:<16}{row['params']:>8,}{row['greedy_return_median']:>24.2f}{per_seed:>20}"
            f"{row['frames_per_s_median']:>10.0f}",
            flush=True,
        )
    path = write_results(
        "ppo_memory_cells",
        {
            "task": "CueRecallEnv(num_cues=2, length 6-10)",
            "memoryless_optimum": 0.5,
            "frames": args.frames,
            "seeds": args.seeds,
            "summary": summary,
            "runs": runs,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
