"""``recat-rl eval``: roll out a trained checkpoint on the tasks and write every artefact.

    recat-rl eval --checkpoint runs/count --tasks count --episodes 20 --num-envs 4

Writes ``eval_info.json``, ``eval.md``, ``stages.png`` and ``videos/`` under ``--out``
(default ``<checkpoint run>/eval``); see :func:`recat_rl.evaluation.evaluate`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import tyro

import recat_rl.baselines  # noqa: F401  (registers the baselines' families: their folders load)
from recat_rl.evaluation.evaluate import evaluate
from recat_rl.modules.policy import ChunkedPolicy


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Evaluate a checkpoint."""

    checkpoint: str
    """a run folder (its latest checkpoint), a checkpoint step folder or a save_pretrained one"""
    tasks: tuple[str, ...] = ("count",)
    """tasks to evaluate on"""
    episodes: int = 20
    """rollouts per task (randomised starts, seeds seed .. seed + episodes - 1)"""
    num_envs: int = 4
    """parallel envs (processes)"""
    seed: int = 0
    out: str | None = None
    """output folder (default: <run>/eval)"""
    videos: int = 2
    """rollout videos per task"""
    image_size: int = 64
    """camera resolution of the envs (must match the policy's)"""
    layout_seed: int | None = None
    """fixed scene but for the memory cue, as in ``recat-rl collect --layout-seed``"""
    max_steps: int | None = None
    """step limit per episode (default: the task's)"""
    ema: bool = True
    """use the EMA weights when the checkpoint has them"""
    name: str | None = None
    """method name in the tables"""


def run(config: EvalConfig) -> dict:
    policy = ChunkedPolicy.from_pretrained(config.checkpoint, ema=config.ema)
    out = Path(config.out) if config.out else _run_dir(Path(config.checkpoint)) / "eval"
    return evaluate(
        policy,
        list(config.tasks),
        episodes=config.episodes,
        num_envs=config.num_envs,
        seed=config.seed,
        out_dir=out,
        videos=config.videos,
        name=config.name,
        env_options=_env_options(config),
        max_steps=config.max_steps,
    )


def _env_options(config: EvalConfig) -> dict:
    options: dict = {"image_size": config.image_size}
    if config.layout_seed is not None:
        options["layout_seed"] = config.layout_seed
    return options


def _run_dir(path: Path) -> Path:
    return path.parent.parent if path.parent.name == "checkpoints" else path


def main(argv: list[str] | None = None) -> int:
    config = tyro.cli(EvalConfig, args=argv, prog="recat-rl eval", description=__doc__)
    aggregated = run(config)
    for task, block in aggregated["tasks"].items():
        print(f"{task}: success {block['success_rate']:.0%} over {block['episodes']} episodes")
    return 0
