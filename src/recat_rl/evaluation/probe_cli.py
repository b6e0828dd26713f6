"""``recat-rl probe``: what a trained policy's memory holds, by held-out linear probes.

    recat-rl probe --checkpoint runs/demo/count/recat runs/demo/count/no_memory --tasks count

For every checkpoint (a run folder or a step folder; named in the output by the last parts of
its run folder that tell the runs apart, e.g. ``demo_seed0/count/recat``) and task, roll the
policy out on ``episodes`` held-out scenes and probe its features for the task's hidden state
(:mod:`recat_rl.evaluation.probes`): ``z`` (the memoryless control), every memory block's
output and ``m``.

Held-out scenes: the envs are built with the options of the run's demonstrations (read from the
dataset's manifest: image size, control rate, layout and its jitter, and the instruction when
the task is the dataset's; a dataset of several instructions gives rollout ``i`` the
``i % n``-th, as the study's evaluation does), and reset from seeds
``seed .. seed + episodes - 1``; a seed that a demonstration attempt used
(``manifest seed .. + next_attempt``) is refused, so no rollout starts where a demonstration
did.

Output: ``--out`` (default ``benchmarks/results/probes.json``, written atomically) with the
machine, the config, and per checkpoint and task the rollouts (seeds, instructions, lengths,
success), the folds (episodes fitted on / held out), and per target and feature the held-out
``score`` (accuracy or R²), the ``chance`` score, the per-fold scores, the score over the
episode (``by_progress``) and, for discrete targets, by the steps since the target last changed
(``by_lag``: 0 .. 5, then 6 or more; ``lag_steps`` counts the rows of each bin), and on the
steps of the successful and of the failed rollouts apart (``by_outcome``; ``outcome_steps``
counts them: a failed rollout's count is the env's, which the policy's memory may not share);
the plot of those curves beside it (same name, ``.png``). One torch thread.

Examples:
    >>> import contextlib, io
    >>> err = io.StringIO()
    >>> from recat_rl.cli import main
    >>> with contextlib.redirect_stderr(err):
    ...     main(["probe", "--checkpoint", "no/such/run"])
    2
    >>> "no/such/run" in err.getvalue()
    True
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro

import recat_rl.baselines  # noqa: F401  (registers the baselines' families: their folders load)
from recat_rl.data.episodes import read_manifest
from recat_rl.evaluation.cli import _run_dir
from recat_rl.evaluation.probes import (
    Rollouts,
    fit_probe,
    held_out_score,
    lag_curve,
    progress_curve,
    record_rollouts,
    steps_since_change,
    task_targets,
)
from recat_rl.files import write_json_atomic
from recat_rl.logs import machine
from recat_rl.modules.policy import ChunkedPolicy

LAGS = 6
"""the lag curves' last bin: ``>= LAGS`` steps since the target changed"""


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    """Probe the memory of trained checkpoints on held-out rollouts."""

    checkpoint: tuple[str, ...]
    """run folders (their latest checkpoint) or checkpoint step folders"""
    tasks: tuple[str, ...] | None = None
    """tasks to roll out on (default: each checkpoint's dataset task)"""
    episodes: int = 24
    """held-out rollouts per checkpoint and task"""
    seed: int = 10_000
    """reset seed of rollout 0 (rollout i uses seed + i); must miss the demonstrations' seeds"""
    folds: int = 4
    """cross-fitting folds (grouped by episode)"""
    bins: int = 10
    """bins of episode progress for the curves"""
    max_steps: int | None = None
    """step limit per episode (default: the task's)"""
    data: str | None = None
    """the demonstrations' folder (default: the run's run_config.json ``data``)"""
    out: str = "benchmarks/results/probes.json"
    ema: bool = True
    """use the EMA weights when the checkpoint has them"""


def recorded_data(run: Path, config: dict[str, Any]) -> Path:
    """The run's demonstrations folder, from its run config's ``data``. A relative path is
    relative to the folder the training ran in: the run folder less its recorded ``out_dir``
    (so the probe finds the data from any working directory); the working directory when the
    run folder has been moved or renamed since.

    Examples:
        >>> cfg = {"data": "runs/s/count/demos", "train": {"out_dir": "runs/s/count/recat"}}
        >>> recorded_data(Path("/work/runs/s/count/recat"), cfg).as_posix()
        '/work/runs/s/count/demos'
        >>> recorded_data(Path("/elsewhere/recat_v2"), cfg).as_posix()
        'runs/s/count/demos'
    """
    data = Path(config["data"])
    out_dir = Path(config.get("train", {}).get("out_dir", ""))
    if data.is_absolute() or out_dir.is_absolute() or not out_dir.parts:
        return data
    run = run.absolute()
    if run.parts[-len(out_dir.parts) :] != out_dir.parts:
        return data
    return Path(*run.parts[: -len(out_dir.parts)]) / data


def demonstrations(checkpoint: str, data: str | None) -> dict[str, Any]:
    """The manifest of the checkpoint's demonstrations (``data``, else its run config's, see
    :func:`recorded_data`)."""
    if data is None:
        run = _run_dir(Path(checkpoint))
        config = run / "run_config.json"
        if not config.exists():
            raise FileNotFoundError(f"checkpoint: {config} not found; give --data")
        data = recorded_data(run, json.loads(config.read_text()))
    manifest = read_manifest(data)
    if manifest is None:
        raise FileNotFoundError(f"data: no dataset manifest in {data} (give --data)")
    return manifest


def held_out_options(manifest: dict[str, Any], task: str, seed: int, episodes: int) -> dict:
    """The env options of the demonstrations for ``task`` (no instruction for another task),
    after checking that seeds ``seed .. seed + episodes - 1`` miss every demonstration attempt.

    Examples:
        >>> m = {"task": "count", "seed": 0, "next_attempt": 40,
        ...      "options": {"image_size": 32, "instruction": "scoop twice"}}
        >>> held_out_options(m, "recall", 10_000, 4)
        {'image_size': 32}
        >>> held_out_options(m, "count", 30, 4)
        Traceback (most recent call last):
        ...
        ValueError: seed: rollouts 30 .. 33 overlap the demonstrations' reset seeds 0 .. 39; use a seed of 40 or more
    """
    first, used = int(manifest["seed"]), int(manifest["next_attempt"])
    if seed < first + used and seed + episodes > first:
        raise ValueError(
            f"seed: rollouts {seed} .. {seed + episodes - 1} overlap the demonstrations' reset "
            f"seeds {first} .. {first + used - 1}; use a seed of {first + used} or more"
        )
    options = dict(manifest["options"])
    if task != manifest["task"]:
        options.pop("instruction", None)
    return options


def held_out_instructions(manifest: dict[str, Any], task: str) -> tuple[str, ...]:
    """The instructions the demonstrations of ``task`` cycled through (``()``: one for all, in
    :func:`held_out_options`); the held-out rollouts cycle through them the same way.

    Examples:
        >>> m = {"task": "count", "instructions": ["scoop once", "scoop twice"]}
        >>> held_out_instructions(m, "count"), held_out_instructions(m, "recall")
        (('scoop once', 'scoop twice'), ())
    """
    return tuple(manifest.get("instructions", ())) if task == manifest["task"] else ()


def probe_rollouts(rollouts: Rollouts, folds: int, bins: int) -> dict[str, Any]:
    """Every target of ``rollouts.task`` probed from every recorded feature (JSON-ready)."""
    report: dict[str, Any] = {}
    for name, target in task_targets(rollouts.task).items():
        rows, values = rollouts.targets[name]
        episodes = rollouts.episode[rows]
        entry: dict[str, Any] = {"kind": target.kind, "doc": target.doc, "steps": int(rows.size)}
        if np.unique(episodes).size < 2 or np.unique(values, axis=0).shape[0] < 2:
            entry["skipped"] = "defined in fewer than 2 episodes, or constant"
            report[name] = entry
            continue
        entry["metric"] = "accuracy" if target.kind == "discrete" else "r2"
        if target.kind == "discrete":
            labels, counts = np.unique(values, return_counts=True)
            entry["classes"] = {str(k): int(c) for k, c in zip(labels, counts, strict=True)}
            since = steps_since_change(values, episodes)
            entry["lag_steps"] = np.bincount(np.minimum(since, LAGS), minlength=LAGS + 1).tolist()
        succeeded = np.array([rollouts.results[e].success for e in episodes])
        entry["outcome_steps"] = {
            "success": int(succeeded.sum()),
            "failure": int((~succeeded).sum()),
        }
        entry["features"] = {}
        for feature, matrix in rollouts.features.items():
            result = fit_probe(matrix[rows], values, episodes, target.kind, folds)
            entry["features"][feature] = {
                "score": result.score,
                "fold_scores": result.fold_scores,
                "by_progress": progress_curve(result, values, rollouts.progress[rows], bins),
            }
            entry["features"][feature]["by_outcome"] = {
                outcome: held_out_score(target.kind, values[rows_of], result.predicted[rows_of])
                if rows_of.any()
                else None
                for outcome, rows_of in (("success", succeeded), ("failure", ~succeeded))
            }
            if target.kind == "discrete":
                entry["features"][feature]["by_lag"] = lag_curve(result, values, since, LAGS)
            entry["chance"] = result.chance
            entry["folds"] = [{"fitted": f, "held_out": h} for f, h in result.folds]
        report[name] = entry
    return report


def run(config: ProbeConfig) -> dict[str, Any]:
    """Roll out, probe and write ``config.out`` and its plot; returns the written dict."""
    if config.episodes < 2:
        raise ValueError(
            f"episodes: expected at least 2 (probes are held out by episode), got {config.episodes}"
        )
    if not config.checkpoint:
        raise ValueError("checkpoint: expected at least one run folder")
    torch.set_num_threads(1)
    tic = time.perf_counter()
    policies: dict[str, Any] = {}
    names = run_names([_run_dir(Path(c)) for c in config.checkpoint])
    for checkpoint, name in zip(config.checkpoint, names, strict=True):
        manifest = demonstrations(checkpoint, config.data)
        tasks = config.tasks or (manifest["task"],)
        for task in tasks:
            task_targets(task)
            held_out_options(manifest, task, config.seed, config.episodes)
        policy = ChunkedPolicy.from_pretrained(checkpoint, ema=config.ema)
        entry: dict[str, Any] = {
            "checkpoint": str(checkpoint),
            "summary": policy.summary(),
            "tasks": {},
        }
        for task in tasks:
            start = time.perf_counter()
            options = held_out_options(manifest, task, config.seed, config.episodes)
            rollouts = record_rollouts(
                policy,
                task,
                episodes=config.episodes,
                seed=config.seed,
                env_options=options,
                max_steps=config.max_steps,
                instructions=held_out_instructions(manifest, task) or None,
            )
            rolled = time.perf_counter() - start
            entry["tasks"][task] = {
                "env_options": options,
                "seeds": [r.seed for r in rollouts.results],
                "instructions": [r.instruction for r in rollouts.results],
                "lengths": [r.length for r in rollouts.results],
                "success": [r.success for r in rollouts.results],
                "success_rate": float(np.mean([r.success for r in rollouts.results])),
                "features": {k: int(v.shape[1]) for k, v in rollouts.features.items()},
                "targets": probe_rollouts(rollouts, config.folds, config.bins),
                "wall_s": {"rollouts": rolled, "probes": time.perf_counter() - start - rolled},
            }
        policies[name] = entry
    result = {
        "machine": machine(),
        "config": dataclasses.asdict(config),
        "policies": policies,
        "wall_s": time.perf_counter() - tic,
    }
    out = Path(config.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, result)
    plot_probes(result, out.with_suffix(".png"))
    return result


def plot_probes(result: dict[str, Any], path: Path) -> None:
    """One panel per probed (checkpoint, task, target): the held-out score over the episode of
    every feature (``z`` dashed, ``m`` bold, the blocks thin), the chance score dotted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        (policy, task, name, entry)
        for policy, block in result["policies"].items()
        for task, t in block["tasks"].items()
        for name, entry in t["targets"].items()
        if "features" in entry
    ]
    cols = max(1, min(len(panels), 4))
    rows = max(1, -(-len(panels) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.2 * rows), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    if not panels:
        axes[0, 0].text(0.5, 0.5, "no target varied: nothing probed", ha="center")
    for ax, (policy, task, name, entry) in zip(axes.flat, panels, strict=False):
        for feature, probe in entry["features"].items():
            curve = np.array([np.nan if v is None else v for v in probe["by_progress"]])
            x = (np.arange(curve.size) + 0.5) / curve.size
            style = {"z": dict(ls="--", lw=1.5), "m": dict(lw=2.5)}.get(feature, dict(lw=0.8))
            ax.plot(x, curve, label=f"{feature} ({probe['score']:.2f})", **style)
        ax.axhline(entry["chance"], color="grey", ls=":", label=f"chance ({entry['chance']:.2f})")
        ax.set_title(f"{policy} / {task}: {name}", fontsize=9)
        ax.set_xlabel("episode progress t / length")
        ax.set_ylabel("held-out " + entry["metric"])
        ax.set_ylim(-0.05 if entry["metric"] == "accuracy" else -1.0, 1.05)
        ax.legend(fontsize=6, loc="lower left")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def run_names(runs: list[Path]) -> list[str]:
    """A name per run folder: its last path parts, as few as tell the runs apart.

    Examples:
        >>> run_names([Path("runs/a/count/recat"), Path("runs/b/count/recat"), Path("x/gru")])
        ['a/count/recat', 'b/count/recat', 'gru']
        >>> run_names([Path("runs/recat"), Path("./runs/recat")])
        Traceback (most recent call last):
        ...
        ValueError: checkpoint: runs/recat is given twice; expected distinct run folders
    """
    real = [p.resolve() for p in runs]
    for i, p in enumerate(real):
        if p in real[:i]:
            raise ValueError(f"checkpoint: {runs[i]} is given twice; expected distinct run folders")
    full = [Path(os.path.abspath(p)) for p in runs]  # as given: a link keeps its own name
    names = []
    for p in full:
        others = [q for q in full if q != p]
        k = 1
        while any(q.parts[-k:] == p.parts[-k:] for q in others):
            k += 1
        names.append("/".join(p.parts[-k:]))
    return names


def main(argv: list[str] | None = None) -> int:
    config = tyro.cli(ProbeConfig, args=argv, prog="recat-rl probe", description=__doc__)
    result = run(config)
    for policy, block in result["policies"].items():
        for task, t in block["tasks"].items():
            for name, entry in t["targets"].items():
                if "features" not in entry:
                    print(f"{policy} {task} {name}: skipped ({entry['skipped']})")
                    continue
                scores = "  ".join(f"{f} {p['score']:.3f}" for f, p in entry["features"].items())
                print(
                    f"{policy} {task} {name} [{entry['metric']}, chance {entry['chance']:.3f}]: {scores}"
                )
    print(f"wrote {config.out} in {result['wall_s']:.0f} s")
    return 0
