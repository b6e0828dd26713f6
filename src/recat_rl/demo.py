"""``recat-rl demo``: the whole story on one task, on a CPU, with no downloads.

1. collect ``demos`` expert demonstrations (``recat-rl collect``);
2. train the ``small`` ReCAT policy and the same policy without memory (``recat-rl train``);
3. evaluate both on held-out starts (``recat-rl eval``: seeds from 10_000 on, the demos use
   0 ..), and print the paper-style stage-wise comparison.

Everything lands under ``--out``: ``demos/``, ``recat/`` and ``no_memory/`` (runs with
checkpoints and ``eval/``), ``comparison.md`` and ``demo.json`` (success rates, stage counts and
the wall time of every stage). Rerunning continues where it stopped: collection resumes, a
finished training run is reused, an unfinished one resumes from its checkpoint.

``recat-rl bench demo`` runs the same and also writes ``benchmarks/results/demo.json``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import tyro

from recat_rl.data.collect import CollectConfig, collect
from recat_rl.evaluation.evaluate import evaluate
from recat_rl.evaluation.report import markdown_table, summary_table
from recat_rl.training.checkpoint import latest_checkpoint, load_checkpoint, write_json_atomic
from recat_rl.training.config import TrainConfig
from recat_rl.training.imitation import ImitationConfig, PolicyConfig, load_policy, train

METHODS = {"recat": True, "no_memory": False}
EVAL_SEED = 10_000


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Collect, train ReCAT and a memoryless policy, evaluate both."""

    out: str = "runs/demo"
    """run folder"""
    task: str = "count"
    """task (count, timer, recall, pick_place)"""
    demos: int = 50
    """expert demonstrations"""
    preset: str = "tiny"
    """policy size: tiny (CPU demo), small or paper"""
    image_size: int = 32
    """camera resolution"""
    steps: int = 300
    """training steps per policy"""
    batch_size: int = 2
    """episodes per training batch"""
    lr: float = 1e-3
    episodes: int = 10
    """evaluation rollouts per policy"""
    num_envs: int = 4
    """parallel evaluation envs"""
    max_steps: int | None = None
    """step limit of evaluation episodes (default: the task's)"""
    videos: int = 1
    seed: int = 0


def _train(cfg: DemoConfig, name: str, memory: bool) -> Path:
    run = Path(cfg.out) / name
    ckpt = latest_checkpoint(run)
    if ckpt is not None and load_checkpoint(ckpt).trainer_state["step"] >= cfg.steps:
        return run  # finished earlier
    train(
        ImitationConfig(
            data=str(Path(cfg.out) / "demos"),
            policy=PolicyConfig(preset=cfg.preset, memory=memory, image_size=cfg.image_size),
            train=TrainConfig(
                steps=cfg.steps,
                batch_size=cfg.batch_size,
                lr=cfg.lr,
                warmup_steps=max(1, cfg.steps // 20),
                log_every=max(1, cfg.steps // 20),
                checkpoint_every=max(1, cfg.steps // 4),
                out_dir=str(run),
                seed=cfg.seed,
            ),
            resume=ckpt is not None,
        )
    )
    return run


def run_demo(cfg: DemoConfig) -> dict:
    out = Path(cfg.out)
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    collect(
        CollectConfig(
            task=cfg.task,
            episodes=cfg.demos,
            out=str(out / "demos"),
            seed=cfg.seed,
            image_size=cfg.image_size,
        )
    )
    times["collect_s"] = time.perf_counter() - t0
    aggregated = {}
    for name, memory in METHODS.items():
        t0 = time.perf_counter()
        run = _train(cfg, name, memory)
        times[f"train_{name}_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        aggregated[name] = evaluate(
            load_policy(run),
            cfg.task,
            episodes=cfg.episodes,
            num_envs=cfg.num_envs,
            seed=EVAL_SEED,
            out_dir=run / "eval",
            videos=cfg.videos,
            name=name,
            env_options={"image_size": cfg.image_size},
            max_steps=cfg.max_steps,
        )
        times[f"eval_{name}_s"] = time.perf_counter() - t0
    times["total_s"] = sum(times.values())
    table = markdown_table(aggregated) + "\n\n" + summary_table(aggregated) + "\n"
    (out / "comparison.md").write_text(table)
    result = {
        "config": dataclasses.asdict(cfg),
        "success": {m: a["tasks"][cfg.task]["success_rate"] for m, a in aggregated.items()},
        "success_ci": {m: a["tasks"][cfg.task]["success_ci"] for m, a in aggregated.items()},
        "wall_time": times,
        "aggregated": aggregated,
    }
    write_json_atomic(out / "demo.json", result)
    print(table)
    print(json.dumps({"success": result["success"], "wall_time_s": times}, indent=1))
    return result


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(DemoConfig, args=argv, prog="recat-rl demo", description=__doc__)
    try:
        run_demo(cfg)
    except (ValueError, FileNotFoundError) as err:
        print(f"recat-rl demo: {err}", file=sys.stderr)
        return 2
    return 0


def bench(argv: list[str] | None = None) -> int:
    """``recat-rl bench demo``: the demo, recorded to ``benchmarks/results/demo.json``."""
    cfg = tyro.cli(DemoConfig, args=argv, prog="recat-rl bench demo", description=__doc__)
    result = run_demo(cfg)
    path = Path("benchmarks/results")
    path.mkdir(parents=True, exist_ok=True)
    keep = {k: result[k] for k in ("config", "success", "success_ci", "wall_time")}
    write_json_atomic(path / "demo.json", keep)
    return 0
