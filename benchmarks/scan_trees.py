"""The memory cells of two checkouts side by side: one change's effect, measured in one run.

A kernel change is measured against the code before it, not against an older results file: on
this kind of machine the speed moves by tens of percent between runs (and differently for
GEMM-bound and memory-bound work), so two runs' ratios are not comparable. Each round starts one
subprocess per tree (``--tree LABEL=SRC`` and this checkout as ``after``, the order alternating
between rounds), case and module, and each measures its module ``--calls`` times; a time is the
median over rounds of the per-round medians. One module per process: in a shared process a
module's time depended on what the one before it had allocated (TorchRL's GRUModule, the same
code in both trees, ran 12% slower after the other tree's cells). The cases, every rule and
TorchRL's ``GRUModule`` as the peer:

- ``ppo_minibatch``: the memory cell as ``make_memory_cell(rule, 128)`` builds it (the PPO
  benchmark's cells), recurrent mode over ``[4, 128]``, forward + backward, one thread;
- ``batch16_T1024``: the cell at ``GRUModule(256)``'s parameter count
  (``benchmarks/memory_cells.py``'s cells), recurrent mode over ``[16, 1024]`` without the
  ``("next", state)`` grid, forward only, two threads.

::

    git worktree add /tmp/before 9d4ff37
    python benchmarks/scan_trees.py --tree before=/tmp/before/src   # results/scan_trees.json

The worker uses only APIs both trees have (``make_memory_cell``, ``mixer_class``,
``count_parameters``, ``MemoryCell.next_state``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

RULES = ("mamba2", "mamba3", "gated_deltanet", "gated_deltanet2")
CASES = {"ppo_minibatch": (128, 4, 128, 1, True), "batch16_T1024": (256, 16, 1024, 2, False)}
FIELDS = ("width", "batch", "T", "threads", "backward")
"""case -> (width, batch, T, threads, backward)"""
KEYS = dict(in_key="x", out_key="y")
WARMUP = 3


def _cell(name: str, width: int, matched: bool):
    from recat_rl.modules import make_memory_cell
    from recat_rl.nn import count_parameters, mixer_class

    gru = make_memory_cell("gru", width, **KEYS)
    if name == "GRUModule":
        return gru
    options = mixer_class(name).example_options_at(width) if matched else {}
    budget = dict(param_budget=count_parameters(gru)) if matched else {}
    cell = make_memory_cell(name, width, **budget, **options, **KEYS)
    cell.next_state = False  # no ("next", state) grid: what a loss reads
    return cell


def _worker(case: str, name: str, calls: int) -> float:
    """The median of ``calls`` timed calls (ms) of module ``name`` on ``case``, after
    ``WARMUP`` calls (a fresh process's first calls of the large case ran up to 2x slower)."""
    import torch
    from tensordict import TensorDict
    from torchrl.modules import set_recurrent_mode

    width, batch, T, threads, backward = CASES[case]
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cell = _cell(name, width, matched=case == "batch16_T1024")
    x = torch.randn(batch, T, width, requires_grad=backward)
    is_init = torch.zeros(batch, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    seq = TensorDict({"x": x, "is_init": is_init}, [batch, T])
    times = []
    for _ in range(WARMUP + calls):
        start = time.perf_counter()
        with set_recurrent_mode(True), torch.set_grad_enabled(backward):
            y = cell(seq.copy())["y"]
            if backward:
                y.square().sum().backward()
        times.append(1000 * (time.perf_counter() - start))
    return statistics.median(times[WARMUP:])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tree", action="append", default=[], help="LABEL=SRC: another checkout's src")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--calls", type=int, default=7, help="calls per case and round")
    p.add_argument("--name", default="scan_trees", help="results file stem")
    p.add_argument("--worker", nargs=2, metavar=("CASE", "MODULE"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        print(json.dumps(_worker(*args.worker, args.calls)))
        return
    here = Path(__file__).resolve().parent
    trees = [tuple(t.split("=", 1)) for t in args.tree] + [("after", str(here.parent / "src"))]
    for label, src in trees:
        if not (Path(src) / "recat_rl").is_dir():
            raise SystemExit(f"--tree {label}={src}: expected a src folder holding recat_rl")
    start = time.perf_counter()
    modules = ("GRUModule", *RULES)
    rounds: dict[str, list[dict]] = {label: [] for label, _ in trees}
    for r in range(args.rounds):
        for label, src in trees if r % 2 == 0 else trees[::-1]:
            env = {**os.environ, "PYTHONPATH": os.pathsep.join([src, str(here)])}
            times: dict[str, dict[str, float]] = {case: {} for case in CASES}
            for case in CASES:
                for name in modules:
                    cmd = [sys.executable, __file__, "--worker", case, name]
                    cmd += ["--calls", str(args.calls)]
                    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
                    if done.returncode:
                        raise SystemExit(
                            f"tree {label}, {case}, {name}: worker failed\n{done.stderr[-2000:]}"
                        )
                    times[case][name] = json.loads(done.stdout.strip().splitlines()[-1])
            rounds[label].append(times)
            print(f"round {r + 1}/{args.rounds} {label} done", flush=True)
    summary = {
        label: {
            case: {name: statistics.median(rd[case][name] for rd in runs) for name in runs[0][case]}
            for case in CASES
        }
        for label, runs in rounds.items()
    }
    labels = [label for label, _ in trees]
    head = "".join(f"{lb + ' ms':>14}" for lb in labels) + "".join(
        f"{lb + ' / GRU':>14}" for lb in labels
    )
    print(f"\n{'case':<15}{'module':<18}{head}")
    for case in CASES:
        for name in summary["after"][case]:
            ms = [summary[lb][case][name] for lb in labels]
            vs = [summary[lb][case][name] / summary[lb][case]["GRUModule"] for lb in labels]
            row = "".join(f"{m:>14.1f}" for m in ms) + "".join(f"{v:>14.2f}" for v in vs)
            print(f"{case:<15}{name:<18}{row}")
    from _common import write_results

    path = write_results(
        args.name,
        dict(
            command="python benchmarks/scan_trees.py " + " ".join(sys.argv[1:]),
            trees=dict(trees),
            cases={c: dict(zip(FIELDS, v, strict=True)) for c, v in CASES.items()},
            rounds=args.rounds,
            calls=args.calls,
            wall_s=time.perf_counter() - start,
            summary_ms=summary,
            runs_ms=rounds,
        ),
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
