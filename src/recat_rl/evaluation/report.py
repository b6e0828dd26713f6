"""Aggregation of evaluation episodes, ``eval_info.json`` and the paper's Markdown tables.

:func:`aggregate` turns a list of :class:`~recat_rl.evaluation.rollout.EpisodeResult` (one or
more tasks) into one block (the ``"aggregated"`` block of ``eval_info.json``):

- ``confidence``: the level of every interval (0.95);
- ``tasks[<task>]``: ``episodes``, ``successes``, ``success_rate``, ``success_ci``
  (``[low, high]`` Wilson interval), ``stages`` (``{column: {"label", "count", "rate"}}`` in
  the order of the paper's stage-wise table, see :mod:`recat_rl.evaluation.stages`),
  ``mean_length`` (steps), ``sparc`` (mean over the episodes where it is defined, or ``None``)
  and ``latency`` (as ``latency`` below, over this task's steps); when the task's episodes had
  more than one instruction (``run_episodes(..., instructions=...)``), ``instructions``:
  ``{instruction: the same block over that instruction's episodes}``, in order of first
  appearance (the per-instruction stage tables of :func:`instruction_table`);
- ``average``: ``success_rate`` (the mean of the tasks' success rates, the paper's "Avg."),
  ``tasks``, ``episodes``, ``successes``, ``pooled_success_rate`` and ``pooled_success_ci``
  (all episodes pooled: the paper's "8.3% (95% Wilson CI [3.6%, 18.1%])" for 5 of 60);
- ``latency``: :func:`~recat_rl.evaluation.metrics.latency_stats` of the policy-call time of
  every step of every episode (``median_ms``, ``p95_ms``, ``mean_ms``, ``rate_hz``, ``calls``;
  a batched call counts once for each episode it served);
- ``peak_memory``: ``{"megabytes", "kind"}``, the largest high-water mark of the episodes
  (``kind`` ``"rss"`` on CPU, ``"cuda"`` on GPU);
- ``parameters``: ``{"total", "trainable"}`` from ``policy.num_parameters()`` (else counted from
  an ``nn.Module`` policy's parameters), ``None`` without a policy;
- ``sparc``: ``{"mean", "episodes"}`` the mean joint SPARC over the episodes where it is defined.

``eval_info.json`` (:func:`write_eval_info`, written atomically: temp file + ``os.replace``)::

    {"schema_version": 1,
     "per_episode": [{"task", "episode", "seed", "success", "stages": {...}, "length",
                      "terminated", "truncated", "sparc", "instruction", "latency_median_ms",
                      "latency_p95_ms", "peak_memory_mb", "memory_kind", "video"}, ...],
     "aggregated": {... the block above ...}}

Non-finite numbers (an undefined SPARC) are written as ``null``.

Examples:
    >>> from recat_rl.evaluation.rollout import EpisodeResult
    >>> def episode(i, ok):
    ...     return EpisodeResult("recall", i, i, ok, {"on_plate": True, "returned": True,
    ...         "return_error": 0.01, "returned_right": ok, "returned_wrong": not ok},
    ...         100, True, False, -3.0, "put the sponge ...", 400.0, "rss", [0.01] * 100)
    >>> agg = aggregate([episode(0, True), episode(1, False)])
    >>> agg["tasks"]["recall"]["stages"]["returned_wrong"]
    {'label': 'returned to wrong position', 'count': 1, 'rate': 0.5}
    >>> print(markdown_table({"expert": agg}).splitlines()[2])
    | expert | 100 | 50 | 50 | 50 |
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from torch import nn

from recat_rl.evaluation.media import (
    plot_stages,
    side_by_side,
    stage_reached,
    write_video,
)
from recat_rl.evaluation.metrics import latency_stats, wilson_interval
from recat_rl.evaluation.rollout import EpisodeResult
from recat_rl.evaluation.stages import TASK_LABELS, check_methods, stage_columns, task_columns
from recat_rl.files import write_text_atomic

SCHEMA_VERSION = 1

__all__ = [
    "SCHEMA_VERSION",
    "aggregate",
    "combine_tasks",
    "instruction_table",
    "markdown_table",
    "plot_stages",
    "summary_table",
    "write_eval_info",
    "write_video",
]


def _parameters(policy: Any) -> dict[str, int] | None:
    if policy is None:
        return None
    if callable(getattr(policy, "num_parameters", None)):
        total, trainable = policy.num_parameters()
    elif isinstance(policy, nn.Module):
        params = list(policy.parameters())
        total = sum(p.numel() for p in params)
        trainable = sum(p.numel() for p in params if p.requires_grad)
    else:
        return None
    return {"total": int(total), "trainable": int(trainable)}


def _sparc(episodes: Sequence[EpisodeResult]) -> tuple[float | None, int]:
    values = [e.sparc for e in episodes if math.isfinite(e.sparc)]
    return (float(np.mean(values)) if values else None), len(values)


def _latency(episodes: Sequence[EpisodeResult]) -> dict[str, float] | None:
    seconds = [s for e in episodes for s in e.latency_s]
    return latency_stats(seconds) if seconds else None


def _task_block(task: str, episodes: list[EpisodeResult], confidence: float) -> dict[str, Any]:
    by_instruction: dict[str, list[EpisodeResult]] = {}
    for e in episodes:
        by_instruction.setdefault(e.instruction, []).append(e)
    n = len(episodes)
    k = sum(e.success for e in episodes)
    columns = stage_columns(task, [e.stages for e in episodes])
    stages = {}
    for column in columns:
        count = sum(column.counts(e.stages, e.success) for e in episodes)
        stages[column.key] = {"label": column.label, "count": count, "rate": count / n}
    return {
        "episodes": n,
        "successes": k,
        "success_rate": k / n,
        "success_ci": list(wilson_interval(k, n, confidence)),
        "stages": stages,
        "mean_length": float(np.mean([e.length for e in episodes])),
        "sparc": _sparc(episodes)[0],
        "latency": _latency(episodes),
    } | (
        {"instructions": {i: _task_block(task, e, confidence) for i, e in by_instruction.items()}}
        if len(by_instruction) > 1
        else {}
    )


def _average(tasks: Mapping[str, Mapping[str, Any]], confidence: float) -> dict[str, Any]:
    """The ``average`` block: mean task success and the pooled rate with its interval."""
    n = sum(t["episodes"] for t in tasks.values())
    k = sum(t["successes"] for t in tasks.values())
    return {
        "success_rate": float(np.mean([t["success_rate"] for t in tasks.values()])),
        "tasks": len(tasks),
        "episodes": n,
        "successes": k,
        "pooled_success_rate": k / n,
        "pooled_success_ci": list(wilson_interval(k, n, confidence)),
    }


def aggregate(
    results: Sequence[EpisodeResult], *, policy: Any = None, confidence: float = 0.95
) -> dict[str, Any]:
    """The aggregated block of a list of episodes (see the module docstring for its keys)."""
    if not results or not all(isinstance(r, EpisodeResult) for r in results):
        raise ValueError("results: expected a non-empty list of EpisodeResult")
    by_task: dict[str, list[EpisodeResult]] = {}
    for r in results:
        by_task.setdefault(r.task, []).append(r)
    tasks = {t: _task_block(t, eps, confidence) for t, eps in by_task.items()}
    mean_sparc, sparc_count = _sparc(results)
    peak = max(results, key=lambda r: r.peak_memory_mb)
    return {
        "confidence": confidence,
        "tasks": tasks,
        "average": _average(tasks, confidence),
        "latency": _latency(results),
        "peak_memory": {"megabytes": peak.peak_memory_mb, "kind": peak.memory_kind},
        "parameters": _parameters(policy),
        "sparc": {"mean": mean_sparc, "episodes": sparc_count},
    }


def combine_tasks(blocks: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One aggregated block from blocks of disjoint tasks (one policy per task, same method).

    ``tasks`` are merged; ``average`` is recomputed exactly from the task counts; ``peak_memory``
    is the largest; ``parameters`` the first block's (one policy per task: the same
    architecture); ``latency`` is the call-weighted combination of the blocks' stats (the
    median as the median of the blocks' medians, so it is approximate across tasks) and
    ``sparc`` the episode-weighted mean.

    Examples:
        >>> blk = lambda t, k: {"confidence": 0.95, "tasks": {t: {"episodes": 2, "successes": k,
        ...     "success_rate": k / 2}}, "latency": None, "peak_memory": {"megabytes": 1.0,
        ...     "kind": "rss"}, "parameters": None, "sparc": {"mean": None, "episodes": 0}}
        >>> c = combine_tasks([blk("count", 2), blk("timer", 0)])
        >>> c["average"]["success_rate"], c["average"]["pooled_success_rate"]
        (0.5, 0.5)
    """
    if not blocks:
        raise ValueError("blocks: expected one or more aggregated blocks")
    tasks: dict[str, Any] = {}
    for block in blocks:
        overlap = sorted(set(tasks) & set(block["tasks"]))
        if overlap:
            raise ValueError(f"blocks: task {overlap} appears in more than one block")
        tasks.update(block["tasks"])
    confidence = blocks[0]["confidence"]
    latencies = [b["latency"] for b in blocks if b.get("latency")]
    latency = None
    if latencies:
        calls = sum(lat["calls"] for lat in latencies)
        median = float(np.median([lat["median_ms"] for lat in latencies]))
        latency = {
            "median_ms": median,
            "p95_ms": max(lat["p95_ms"] for lat in latencies),
            "mean_ms": sum(lat["mean_ms"] * lat["calls"] for lat in latencies) / calls,
            "rate_hz": 1e3 / median if median > 0 else math.inf,
            "calls": calls,
        }
    sparcs = [b["sparc"] for b in blocks if b["sparc"]["mean"] is not None]
    sparc_n = sum(s["episodes"] for s in sparcs)
    return {
        "confidence": confidence,
        "tasks": tasks,
        "average": _average(tasks, confidence),
        "latency": latency,
        "peak_memory": max((b["peak_memory"] for b in blocks), key=lambda m: m["megabytes"]),
        "parameters": blocks[0]["parameters"],
        "sparc": {
            "mean": sum(s["mean"] * s["episodes"] for s in sparcs) / sparc_n if sparc_n else None,
            "episodes": sparc_n,
        },
    }


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _episode_entry(r: EpisodeResult) -> dict[str, Any]:
    latency = latency_stats(r.latency_s) if r.latency_s else None
    return {
        "task": r.task,
        "episode": r.episode,
        "seed": r.seed,
        "success": r.success,
        "stages": dict(r.stages),
        "length": r.length,
        "terminated": r.terminated,
        "truncated": r.truncated,
        "sparc": r.sparc,
        "instruction": r.instruction,
        "latency_median_ms": None if latency is None else latency["median_ms"],
        "latency_p95_ms": None if latency is None else latency["p95_ms"],
        "peak_memory_mb": r.peak_memory_mb,
        "memory_kind": r.memory_kind,
        "video": r.video,
    }


def write_eval_info(
    path: str | os.PathLike, results: Sequence[EpisodeResult], aggregated: Mapping[str, Any]
) -> Path:
    """Write ``eval_info.json`` (schema in the module docstring) atomically; return its path."""
    path = Path(path)
    payload = {
        "schema_version": SCHEMA_VERSION,
        "per_episode": [_episode_entry(r) for r in results],
        "aggregated": aggregated,
    }
    text = json.dumps(_finite(payload), indent=2, allow_nan=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, text + "\n")
    return path


def _pct(rate: float) -> str:
    return f"{100 * rate:.1f}".rstrip("0").rstrip(".")


def markdown_table(aggregated_by_method: Mapping[str, Mapping[str, Any]]) -> str:
    """The paper's stage-wise table (``tab:steps``) in Markdown.

    Rows are methods; for each task (in order of first appearance) its stage columns, the last
    being success, as ``<task>: <column>`` headers; the last column is ``Avg.``, the mean of the
    method's task success rates. Values are % of the task's rollouts; ``--`` marks a task or
    column a method was not evaluated on. A note line under the table gives the rollouts.
    """
    columns = task_columns(aggregated_by_method)
    header = ["Method"]
    for task, cols in columns.items():
        header += [f"{TASK_LABELS.get(task, task)}: {label}" for _, label in cols]
    header.append("Avg.")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method, agg in aggregated_by_method.items():
        cells = [method]
        for task, cols in columns.items():
            stages = agg["tasks"].get(task, {}).get("stages", {})
            cells += [_pct(stages[k]["rate"]) if k in stages else "--" for k, _ in cols]
        cells.append(_pct(agg["average"]["success_rate"]))
        lines.append("| " + " | ".join(cells) + " |")
    rollouts = ", ".join(
        f"{method}: " + ", ".join(f"{t} {b['episodes']}" for t, b in agg["tasks"].items())
        for method, agg in aggregated_by_method.items()
    )
    lines.append("")
    lines.append(f"Values: % of rollouts per task (rollouts: {rollouts}). Avg.: mean task success.")
    return "\n".join(lines)


def instruction_table(aggregated_by_method: Mapping[str, Mapping[str, Any]]) -> str:
    """The stage-wise table per instruction, for each task evaluated on several (``""`` if none).

    One Markdown table per such task: a row per method and instruction, then the method's row
    over all its instructions (``all``); the task's stage columns (as in
    :func:`markdown_table`, their labels generic when the instructions set different counts or
    durations, e.g. ``N scoops``) in % of that row's rollouts, then the rollouts and success
    with its Wilson interval.

    Examples:
        >>> from recat_rl.evaluation.rollout import EpisodeResult
        >>> def episode(i, n, scoops):
        ...     return EpisodeResult("count", i, i, scoops == n, {"scoops": scoops,
        ...         "tool_down": True, "flower_planted": False, "count_target": n,
        ...         "plant_flower": False}, 50, True, False, -3.0, f"scoop {n}x", 400.0, "rss")
        >>> agg = aggregate([episode(0, 1, 1), episode(1, 2, 1), episode(2, 1, 1)])
        >>> list(agg["tasks"]["count"]["instructions"])
        ['scoop 1x', 'scoop 2x']
        >>> print(instruction_table({"recat": agg}))
        ### count (plant)
        <BLANKLINE>
        | Method | Instruction | 0 scoops | fewer than N scoops | N scoops | more than N scoops | scoop put down | success | rollouts | success [95% CI] |
        |---|---|---|---|---|---|---|---|---|---|
        | recat | scoop 1x | 0 | -- | 100 | 0 | 100 | 100 | 2 | 100% [34.2, 100] |
        | recat | scoop 2x | 0 | 100 | 0 | 0 | 100 | 0 | 1 | 0% [0, 79.3] |
        | recat | all | 0 | 33.3 | 66.7 | 0 | 100 | 66.7 | 3 | 66.7% [20.8, 93.9] |
    """
    columns = task_columns(aggregated_by_method)
    sections = []
    for task, cols in columns.items():
        blocks = {m: a["tasks"].get(task, {}) for m, a in aggregated_by_method.items()}
        if not any("instructions" in b for b in blocks.values()):
            continue
        header = ["Method", "Instruction", *(label for _, label in cols)]
        header += ["rollouts", "success [95% CI]"]
        lines = [
            f"### {TASK_LABELS.get(task, task)}",
            "",
            "| " + " | ".join(header) + " |",
            "|" + "---|" * len(header),
        ]
        for method, block in blocks.items():
            rows = [*block.get("instructions", {}).items(), ("all", block)] if block else []
            for instruction, row in rows:
                cells = [method, instruction]
                cells += [
                    _pct(row["stages"][k]["rate"]) if k in row["stages"] else "--" for k, _ in cols
                ]
                cells += [str(row["episodes"]), _ci(row, "success_rate", "success_ci")]
                lines.append("| " + " | ".join(cells) + " |")
        sections.append("\n".join(lines))
    return "\n\n".join(sections)


def _ci(block: Mapping[str, Any], rate: str, ci: str) -> str:
    low, high = block[ci]
    return f"{_pct(block[rate])}% [{_pct(low)}, {_pct(high)}]"


def summary_table(aggregated_by_method: Mapping[str, Mapping[str, Any]]) -> str:
    """The paper's compute table (``tab:compute``) plus success with Wilson intervals.

    Rows: success per task and pooled (``rate% [low, high]``), total / trainable parameters,
    peak memory, latency (median and p95) / rate, SPARC; one column per method.

    Examples:
        >>> agg = {"tasks": {}, "average": {"pooled_success_rate": 0.5,
        ...        "pooled_success_ci": [0.2, 0.8]}, "parameters": None, "peak_memory":
        ...        {"megabytes": 512.0, "kind": "rss"}, "latency": None, "sparc": {"mean": None}}
        >>> print(summary_table({"m": agg}).splitlines()[2])
        | success (all tasks pooled) | 50% [20, 80] |
    """
    check_methods(aggregated_by_method)
    methods = list(aggregated_by_method)
    tasks = list(task_columns(aggregated_by_method))
    rows: list[tuple[str, list[str]]] = []
    for task in tasks:
        cells = []
        for m in methods:
            block = aggregated_by_method[m]["tasks"].get(task)
            cells.append("--" if block is None else _ci(block, "success_rate", "success_ci"))
        rows.append((f"success {TASK_LABELS.get(task, task)}", cells))
    aggs = [aggregated_by_method[m] for m in methods]
    rows.append(
        (
            "success (all tasks pooled)",
            [_ci(a["average"], "pooled_success_rate", "pooled_success_ci") for a in aggs],
        )
    )
    rows.append(
        (
            "total / trainable parameters",
            [
                "--"
                if a["parameters"] is None
                else f"{a['parameters']['total'] / 1e6:.2f}M / "
                f"{a['parameters']['trainable'] / 1e6:.2f}M"
                for a in aggs
            ],
        )
    )
    rows.append(
        (
            "peak memory",
            [
                f"{a['peak_memory']['megabytes'] / 1024:.2f} GiB ({a['peak_memory']['kind']})"
                for a in aggs
            ],
        )
    )
    rows.append(
        (
            "latency median (p95) / rate",
            [
                "--"
                if a["latency"] is None
                else f"{a['latency']['median_ms']:.1f} ms ({a['latency']['p95_ms']:.1f} ms) / "
                f"{a['latency']['rate_hz']:.1f} Hz"
                for a in aggs
            ],
        )
    )
    rows.append(
        (
            "SPARC (higher is smoother)",
            ["--" if a["sparc"]["mean"] is None else f"{a['sparc']['mean']:.2f}" for a in aggs],
        )
    )
    lines = ["| Metric | " + " | ".join(methods) + " |", "|" + "---|" * (len(methods) + 1)]
    lines += ["| " + " | ".join([name, *cells]) + " |" for name, cells in rows]
    return "\n".join(lines)


def verdict(aggregated_by_method: Mapping[str, Mapping[str, Any]]) -> str:
    """One line: each task's success of every method, ``rate% [low, high]`` (Wilson interval).

    Examples:
        >>> blk = lambda k: {"tasks": {"count": {"episodes": 10, "successes": k,
        ...     "success_rate": k / 10, "success_ci": list(wilson_interval(k, 10))}}}
        >>> verdict({"recat": blk(7), "no_memory": blk(1)})
        'success on count (plant): recat 70% [39.7, 89.2] vs no_memory 10% [1.8, 40.4] (10 rollouts each)'
    """
    check_methods(aggregated_by_method)
    parts = []
    for task in dict.fromkeys(t for a in aggregated_by_method.values() for t in a["tasks"]):
        blocks = {
            m: a["tasks"][task] for m, a in aggregated_by_method.items() if task in a["tasks"]
        }
        cells = " vs ".join(
            f"{m} {_ci(b, 'success_rate', 'success_ci')}" for m, b in blocks.items()
        )
        counts = {b["episodes"] for b in blocks.values()}
        each = f"{counts.pop()} rollouts each" if len(counts) == 1 else "rollouts differ"
        parts.append(f"{TASK_LABELS.get(task, task)}: {cells} ({each})")
    return "success on " + "; ".join(parts)


def results_aggregated(results: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """``{method: aggregated block}`` of a study's results (``table.json``, ``demo.json``).

    A results file with ``"aggregated"`` (``table.json`` of :func:`recat_rl.study.run_study`)
    gives it as is; one with only ``"success"`` (``{method: {task: rate}}``) and ``"config"``
    (its ``episodes`` per task and method), as ``demo.json``, gives blocks whose one stage
    column is success (``k = round(rate * episodes)`` of ``episodes``) with its Wilson interval.

    Examples:
        >>> agg = results_aggregated({"config": {"episodes": 10},
        ...                           "success": {"recat": {"count": 0.7}}})
        >>> agg["recat"]["tasks"]["count"]["stages"]["success"]["count"]
        7
        >>> results_aggregated({"config": {}})
        Traceback (most recent call last):
        ...
        ValueError: results: expected "aggregated", or "success" and "config.episodes"; got keys ['config']
    """
    if "aggregated" in results:
        check_methods(results["aggregated"])
        return dict(results["aggregated"])
    n = results.get("config", {}).get("episodes")
    if "success" not in results or not isinstance(n, int) or n < 1:
        raise ValueError(
            'results: expected "aggregated", or "success" and "config.episodes"; '
            f"got keys {sorted(results)}"
        )
    aggregated = {}
    for method, rates in results["success"].items():
        tasks = {}
        for task, rate in rates.items():
            k = round(rate * n)
            tasks[task] = {
                "episodes": n,
                "successes": k,
                "success_rate": k / n,
                "success_ci": list(wilson_interval(k, n)),
                "stages": {"success": {"label": "success", "count": k, "rate": k / n}},
            }
        aggregated[method] = {"confidence": 0.95, "tasks": tasks, "average": _average(tasks, 0.95)}
    return aggregated


def results_title(results: Mapping[str, Any], source: str | os.PathLike) -> str:
    """What a figure drawn from ``results`` came from: the file, the run folder and protocol.

    Examples:
        >>> results_title({"config": {"out": "runs/demo", "demos": 40, "steps": 600,
        ...                "episodes": 10}}, "runs/demo/table.json")
        'runs/demo/table.json (run runs/demo): 40 demos, 600 training steps, 10 held-out starts per task and method'
    """
    cfg = results.get("config", {})
    facts = [
        f"{cfg[key]} {words}"
        for key, words in (
            ("demos", "demos"),
            ("steps", "training steps"),
            ("episodes", "held-out starts per task and method"),
        )
        if key in cfg
    ]
    run = f" (run {cfg['out']})" if "out" in cfg else ""
    profile = f", profile {results['profile']}" if "profile" in results else ""
    return f"{source}{run}{profile}: " + ", ".join(facts)


def _pair(methods: Sequence[str]) -> list[str]:
    """ReCAT and the memoryless policy when both ran, else the first two methods."""
    return ["recat", "no_memory"] if {"recat", "no_memory"} <= set(methods) else list(methods[:2])


def _first_episode(eval_dir: Path, task: str) -> dict[str, Any] | None:
    """The first recorded episode of ``task`` in ``eval_dir/eval_info.json`` (or ``None``)."""
    info = eval_dir / "eval_info.json"
    if not info.is_file():
        return None
    episodes = json.loads(info.read_text())["per_episode"]
    recorded = [e for e in episodes if e["task"] == task and e["video"]]
    return min(recorded, key=lambda e: e["episode"]) if recorded else None


def _pane_title(method: str, task: str, episode: Mapping[str, Any]) -> str:
    """``<method>: success`` or ``<method>: failed (reached: <stage>)`` of an episode entry."""
    if episode["success"]:
        return f"{method}: success"
    return f"{method}: failed (reached: {stage_reached(task, {**episode['stages'], 'success': False})})"


def write_study_media(
    out_dir: str | os.PathLike,
    results: Mapping[str, Any],
    eval_dirs: Mapping[tuple[str, str], str | os.PathLike],
) -> str:
    """The figures and videos of a study next to its ``table.md``, linked from it; returns what
    to print: where they are and the :func:`verdict`.

    Writes ``<out_dir>/comparison.png`` (:func:`~recat_rl.evaluation.media.plot_stages` of every
    method, titled by :func:`results_title`) and, for each task, ``side_by_side_<task>.mp4``:
    the first recorded rollout of ReCAT and of the memoryless policy (else the first two
    methods) from ``eval_dirs[(task, method)]`` (an ``evaluate`` folder), when both exist and
    start from the same seed (the same held-out start). Appends a section linking them and the
    rollout videos to ``<out_dir>/table.md``.

    Examples:
        >>> import tempfile
        >>> out = Path(tempfile.mkdtemp())
        >>> results = {"config": {"episodes": 10},
        ...            "success": {"recat": {"count": 0.7}, "no_memory": {"count": 0.1}}}
        >>> print(write_study_media(out, results, {}).splitlines()[-1])
        verdict: success on count (plant): recat 70% [39.7, 89.2] vs no_memory 10% [1.8, 40.4] (10 rollouts each)
        >>> sorted(p.name for p in out.iterdir())
        ['comparison.png', 'table.md']
    """
    out = Path(out_dir)
    aggregated = results_aggregated(results)
    figure = plot_stages(aggregated, out / "comparison.png", title=results_title(results, out))
    lines = ["## Figures and videos", "", f"![stage-wise comparison]({figure.name})", ""]
    printed = [f"comparison figure: {figure}"]
    methods = _pair(list(aggregated))
    for task in task_columns(aggregated):
        first = {
            m: _first_episode(Path(eval_dirs[(task, m)]), task)
            for m in methods
            if (task, m) in eval_dirs
        }
        for m, episode in first.items():
            if episode is not None:
                video = Path(eval_dirs[(task, m)]) / episode["video"]
                lines.append(
                    f"- {m}, {task}, seed {episode['seed']}: [{video.name}]"
                    f"({os.path.relpath(video, out)})"
                )
                printed.append(f"rollout video ({m}, {task}): {video}")
        found = [e for e in first.values() if e is not None]
        if len(found) < 2 or len({e["seed"] for e in found}) != 1:
            continue
        panes = {
            _pane_title(m, task, e): Path(eval_dirs[(task, m)]) / e["video"]
            for m, e in first.items()
        }
        video = side_by_side(panes, out / f"side_by_side_{task}.mp4")
        seed = found[0]["seed"]
        lines.append(
            f"- side by side ({' | '.join(methods)}), {task}, held-out start seed {seed}:"
            f" [{video.name}]({video.name})"
        )
        printed.append(f"side-by-side video ({task}, seed {seed}): {video}")
    line = verdict(aggregated)
    lines += ["", f"Verdict: {line}.", ""]
    table = out / "table.md"
    text = (table.read_text() + "\n" if table.exists() else "") + "\n".join(lines)
    write_text_atomic(table, text)
    printed += [f"table: {table}", f"verdict: {line}"]
    return "\n".join(printed)
