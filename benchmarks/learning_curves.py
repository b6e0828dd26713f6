"""Success and loss against training wall-clock time, ReCAT and the memoryless policy, on the demo.

The demo's recipe (:data:`recat_rl.demo.DEMO`: ``count`` with three scoops, 40 demonstrations
in the narrow layout distribution, tiny preset, 4,000 steps, the two policies trained side by
side with one thread each) with ``--checkpoints`` evenly spaced checkpoints kept. Every
checkpoint of both policies is then evaluated on the demo's 20 held-out rollouts (reset seeds ``EVAL_SEED + i``,
disjoint from the demonstrations': checked), two evaluations at a time.

A checkpoint's time is its training's own clock: the sum, over the trainer's log windows up to
that step, of the window's steps divided by its ``steps_per_s`` (so evaluations and the other
policy's training are not counted; both trainings share the machine, as in the demo). The loss
is the trainer's logged window mean. Each success rate comes with its 95% Wilson interval.

    python benchmarks/learning_curves.py    # -> benchmarks/results/learning_curves.json, .png
    python benchmarks/learning_curves.py --checkpoints 10 --out runs/curves
    python benchmarks/learning_curves.py --steps 40 --checkpoints 2 --demos 2 --episodes 2

A killed run resumes: collection, training and each checkpoint's evaluation pick up what is on
disk under ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import time
from pathlib import Path

from _common import write_results
from recat_rl.demo import DEMO
from recat_rl.evaluation.metrics import wilson_interval
from recat_rl.study import collect_demos, evaluate_checkpoint, study_seeds, train_runs
from recat_rl.training.checkpoint import list_checkpoints, step_of
from recat_rl.workers import worker_pool

TASK = "count"


def scalar_log(run: Path, name: str) -> dict[int, float]:
    """The trainer's logged scalar ``name`` by step (TorchRL's CSV logger: ``step,value``)."""
    path = run / "logs" / "scalars" / f"{name}.csv"
    with path.open() as f:
        return {int(float(step)): float(value) for step, value in csv.reader(f)}


def training_clock(run: Path) -> dict[int, float]:
    """Training seconds at every logged step: the sum of ``window steps / steps_per_s``."""
    clock, elapsed, previous = {}, 0.0, 0
    for step, rate in sorted(scalar_log(run, "steps_per_s").items()):
        elapsed += (step - previous) / rate
        clock[step], previous = elapsed, step
    return clock


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="runs/learning_curves", help="run folder")
    parser.add_argument("--checkpoints", type=int, default=5, help="checkpoints per training")
    parser.add_argument("--steps", type=int, default=DEMO.steps, help="training steps")
    parser.add_argument("--demos", type=int, default=DEMO.demos, help="demonstrations")
    parser.add_argument("--episodes", type=int, default=DEMO.episodes, help="rollouts per point")
    args = parser.parse_args()
    cfg = dataclasses.replace(
        DEMO,
        out=args.out,
        checkpoints=args.checkpoints,
        steps=args.steps,
        demos=args.demos,
        episodes=args.episodes,
        videos=0,
    )
    log_every = max(1, cfg.steps // 20)  # the study's; a checkpoint must fall on a logged step
    every = cfg.steps // max(1, cfg.checkpoints)
    if args.checkpoints < 1 or every < 1 or every % log_every:
        parser.error(
            f"--checkpoints: expected a count whose spacing {cfg.steps} // n is a multiple of the "
            f"log interval {log_every} (e.g. 4, 5, 10), got {args.checkpoints}"
        )
    tic = time.perf_counter()
    collect_demos(cfg, TASK)
    seeds = study_seeds(cfg, TASK)
    if set(seeds["demonstration"]) & set(seeds["evaluation"]):
        raise SystemExit("the demonstration and evaluation seeds overlap")
    task_dir = Path(cfg.out) / TASK
    train_s = {m: s for (_, m), s in train_runs(cfg, [(TASK, m) for m in cfg.methods]).items()}
    jobs = [
        (method, checkpoint)
        for method in cfg.methods
        for checkpoint in list_checkpoints(task_dir / method)
    ]
    with worker_pool(2) as pool:
        futures = [
            pool.submit(
                evaluate_checkpoint,
                cfg,
                TASK,
                checkpoint,
                task_dir / method / "eval_curve" / checkpoint.name,
                method,
            )
            for method, checkpoint in jobs
        ]
        blocks = [f.result() for f in futures]
    curves: dict[str, list[dict]] = {m: [] for m in cfg.methods}
    clocks = {m: training_clock(task_dir / m) for m in cfg.methods}
    losses = {m: scalar_log(task_dir / m, "loss") for m in cfg.methods}
    for (method, checkpoint), block in zip(jobs, blocks, strict=True):
        step, result = step_of(checkpoint), block["tasks"][TASK]
        lo, hi = wilson_interval(result["successes"], result["episodes"])
        curves[method].append(
            {
                "step": step,
                "train_s": clocks[method][step],
                "loss": losses[method][step],
                "success_rate": result["success_rate"],
                "successes": result["successes"],
                "episodes": result["episodes"],
                "wilson_95": [lo, hi],
            }
        )
    payload = {
        "config": dataclasses.asdict(cfg),
        "seeds": seeds,
        "train_wall_s": train_s,
        "curves": curves,
        "wall_s_this_invocation": time.perf_counter() - tic,
    }
    path = write_results("learning_curves", payload)
    plot(curves, path.with_suffix(".png"))
    print(f"{'method':>10} {'step':>5} {'train s':>8} {'loss':>7} {'success':>8}  95% Wilson")
    for method, points in curves.items():
        for p in points:
            lo, hi = p["wilson_95"]
            print(
                f"{method:>10} {p['step']:>5} {p['train_s']:>8.0f} {p['loss']:>7.3f} "
                f"{p['success_rate']:>8.0%}  [{lo:.0%}, {hi:.0%}]"
            )
    print(f"wrote {path} and {path.with_suffix('.png')}")


def plot(curves: dict[str, list[dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_s, ax_l) = plt.subplots(1, 2, figsize=(10, 4))
    for method, points in curves.items():
        t = [p["train_s"] for p in points]
        rate = [p["success_rate"] for p in points]
        lo = [p["wilson_95"][0] for p in points]
        hi = [p["wilson_95"][1] for p in points]
        (line,) = ax_s.plot(t, rate, marker="o", label=method)
        ax_s.fill_between(t, lo, hi, color=line.get_color(), alpha=0.2)
        ax_l.plot(t, [p["loss"] for p in points], marker="o", label=method)
    episodes = next(iter(curves.values()))[0]["episodes"]
    ax_s.set(
        xlabel="training wall-clock (s)",
        ylabel=f"success ({episodes} held-out rollouts)",
        ylim=(0, 1),
    )
    ax_s.set_title("count: success, 95% Wilson")
    ax_l.set(xlabel="training wall-clock (s)", ylabel="loss (window mean)", yscale="log")
    ax_l.set_title("count: training loss")
    for ax in (ax_s, ax_l):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
