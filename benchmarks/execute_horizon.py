"""How many actions of each sampled chunk to execute: success against ``k`` on validation starts.

A chunked policy samples ``K = 16`` actions and executes the first ``k`` before it samples
again (:class:`~recat_rl.modules.action_queue.ChunkedActionQueue`; the memory still advances
at every step). The paper executes ``k = 4`` at its control rate. This benchmark takes the
trained policies of a study (``recat-rl bench demo`` leaves them in ``runs/demo``) and rolls
each out with every ``k`` given, on validation starts: reset seeds
:data:`~recat_rl.study.VALIDATION_SEED` ``+ i``, in the study's scene distribution, apart from
every demonstration's seed and from the evaluation's (checked), so that the ``k`` a profile
keeps is not chosen on the rollouts that report it. Only ``k`` changes: the weights, the
flow's steps and the envs are the study's.

Per task, method and ``k``: successes with the 95% Wilson interval, the rollouts that ran out
of time (truncated) and every rollout's stage fields. Writes
``benchmarks/results/execute_horizon.json`` and prints a table (about eight minutes for the
demo's two policies, three ``k`` and 40 rollouts each)::

    recat-rl bench demo   # trains runs/demo (or use a finished one)
    python benchmarks/execute_horizon.py --out runs/demo --k 4 8 16 --episodes 40
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import torch

from _common import write_results
from recat_rl.demo import DEMO
from recat_rl.evaluation.metrics import wilson_interval
from recat_rl.evaluation.rollout import run_episodes
from recat_rl.study import PROFILES, VALIDATION_SEED, study_seeds
from recat_rl.training.imitation import load_policy

STUDIES = {"demo": DEMO, "quick": PROFILES["quick"]}


def rollouts(cfg, task: str, method: str, k: int, episodes: int) -> dict:
    """``episodes`` validation rollouts of ``cfg``'s trained ``method`` on ``task`` at ``k``."""
    policy = load_policy(Path(cfg.out) / task / method)
    horizon = policy.decoder.horizon
    if not 1 <= k <= horizon:
        raise SystemExit(f"--k: expected 1 <= k <= the chunk's horizon {horizon}, got {k}")
    policy.queue.execute = k
    cycle = cfg.episode_instructions(task)
    start = time.perf_counter()
    results = run_episodes(
        policy,
        task,
        episodes=episodes,
        num_envs=cfg.num_envs,
        seed=VALIDATION_SEED,
        env_options=cfg.env_options(task),
        max_steps=cfg.max_steps,
        instructions=cycle or None,
    )
    successes = sum(r.success for r in results)
    return {
        "task": task,
        "method": method,
        "k": k,
        "episodes": episodes,
        "successes": successes,
        "success_rate": successes / episodes,
        "success_ci": wilson_interval(successes, episodes),
        "truncated": sum(r.truncated for r in results),
        "stages": [r.stages for r in results],
        "eval_s": time.perf_counter() - start,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--study", choices=sorted(STUDIES), default="demo", help="the study's profile")
    p.add_argument("--out", default=None, help="its run folder (default: the profile's)")
    p.add_argument("--tasks", nargs="+", default=None)
    p.add_argument("--methods", nargs="+", default=None)
    p.add_argument("--k", type=int, nargs="+", default=[4, 8, 16])
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--name", default="execute_horizon")
    args = p.parse_args()
    cfg = STUDIES[args.study]
    cfg = dataclasses.replace(cfg, out=args.out or cfg.out)
    tasks, methods = args.tasks or cfg.tasks, args.methods or cfg.methods
    validation = set(range(VALIDATION_SEED, VALIDATION_SEED + args.episodes))
    for task in tasks:
        seeds = study_seeds(cfg, task)
        used = validation & (set(seeds["demonstration"]) | set(seeds["evaluation"]))
        if used:
            raise SystemExit(
                f"{task}: validation seeds {sorted(used)} are also study seeds (demonstrations "
                f"or evaluation); expected validation starts {VALIDATION_SEED} .. "
                f"{VALIDATION_SEED + args.episodes - 1} that the study never used: a study "
                f"seed or --episodes that keeps them apart"
            )
    torch.set_num_threads(cfg.threads or 1)
    start, rows = time.perf_counter(), []
    for task in tasks:
        for method in methods:
            for k in args.k:
                rows.append(rollouts(cfg, task, method, k, args.episodes))
                r = rows[-1]
                print(f"{task} {method} k={k}: {r['successes']}/{r['episodes']}", flush=True)
    path = write_results(
        args.name,
        {
            "command": " ".join(["python benchmarks/execute_horizon.py", *sys.argv[1:]]),
            "study": args.study,
            "out": cfg.out,
            "control_hz": cfg.control_hz,
            "validation_seeds": [VALIDATION_SEED, VALIDATION_SEED + args.episodes - 1],
            "rows": rows,
            "wall_s": time.perf_counter() - start,
        },
    )
    print(f"| task | method | k (s at {cfg.control_hz:g} Hz) | success | 95% CI | truncated |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        low, high = r["success_ci"]
        print(
            f"| {r['task']} | {r['method']} | {r['k']} ({r['k'] / cfg.control_hz:.1f} s) "
            f"| {r['successes']}/{r['episodes']} | [{100 * low:.1f}, {100 * high:.1f}] "
            f"| {r['truncated']} |"
        )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
