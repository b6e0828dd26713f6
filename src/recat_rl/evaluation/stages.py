"""The stage columns of the paper's stage-wise table (``tab:steps``), read from each task class.

Each task reports its raw stage fields at the end of an episode, and its class declares the
columns that turn them into countable outcomes (:meth:`~recat_rl.envs.stages.StagedTask.
stage_columns`; the paper's *Plant*, *Pot timer* and *Sponge* tables are those of
:class:`~recat_rl.envs.count.CountEnv`, :class:`~recat_rl.envs.timer.TimerEnv` and
:class:`~recat_rl.envs.recall.RecallEnv`). :func:`stage_columns` finds the class through the
task registry (:func:`recat_rl.envs.registry.task_class`); a task it does not know (an old
results file's, a ManiSkill task without a stage table) gets one column per boolean stage
field of the first episode, then ``success``. :data:`TASK_LABELS` are the registry's display
names.

Examples:
    >>> episodes = [{"scoops": 2, "tool_down": True, "flower_planted": True, "count_target": 2}]
    >>> [c.label for c in stage_columns("count", episodes)][:4]
    ['0 scoops', '1 scoop', '2 scoops', '3 or more']
    >>> [c.key for c in stage_columns("sorting", [{"sorted": True, "moves": 3}])]
    ['sorted', 'success']
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from recat_rl.envs.registry import TASKS, task_class
from recat_rl.envs.stages import StageColumn, Stages, boolean_columns

__all__ = ["TASK_LABELS", "StageColumn", "check_methods", "stage_columns", "task_columns"]

TASK_LABELS: dict[str, str] = {name: entry.label for name, entry in TASKS.items()}
"""Display names of the tasks in tables and plots (:attr:`recat_rl.envs.registry.TaskEntry.label`)."""


def stage_columns(task: str, episodes: Sequence[Stages]) -> list[StageColumn]:
    """The stage columns of ``task`` (its class's ``stage_columns(episodes)``; ``episodes``,
    final stage dicts, fix the labels' N / T), see the module docstring for unknown tasks."""
    cls = task_class(task)
    if cls is not None and hasattr(cls, "stage_columns"):
        return cls.stage_columns(episodes)
    first = episodes[0] if episodes else {}
    return boolean_columns(k for k, v in first.items() if isinstance(v, bool))


def check_methods(aggregated_by_method: Mapping[str, Mapping[str, Any]]) -> None:
    """Raise ``ValueError`` unless the argument maps method names to ``aggregate`` blocks."""
    if not aggregated_by_method or not all(
        isinstance(a, Mapping) and "tasks" in a for a in aggregated_by_method.values()
    ):
        raise ValueError(
            "aggregated_by_method: expected a non-empty {method: aggregate(...)} mapping"
        )


def task_columns(
    aggregated_by_method: Mapping[str, Mapping[str, Any]],
) -> dict[str, list[tuple[str, str]]]:
    """``{task: [(column key, label), ...]}`` over all methods, in order of first appearance."""
    check_methods(aggregated_by_method)
    columns: dict[str, list[tuple[str, str]]] = {}
    for agg in aggregated_by_method.values():
        for task, block in agg["tasks"].items():
            known = columns.setdefault(task, [])
            for key, stage in block["stages"].items():
                if key not in {k for k, _ in known}:
                    known.append((key, stage["label"]))
    return columns
