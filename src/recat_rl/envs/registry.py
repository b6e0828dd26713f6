"""The one registry of the Panda tasks: short name -> gymnasium id, class, display name.

:data:`TASKS` has one :class:`TaskEntry` per task; everything else about a task (scene,
instruction, stage fields and stage-table columns, expert plan) is its class's (see
:mod:`recat_rl.envs.base`). Adding a task is its module plus one entry here. Short names (for
:func:`recat_rl.envs.make_env`) map to gymnasium ids registered under the ``recat_rl/``
namespace when :mod:`recat_rl.envs` is imported (:func:`register`, from :data:`TASKS`). The
classes are imported on first use (:meth:`TaskEntry.load`), so this module needs no simulator.
ManiSkill3 tasks are named ``maniskill:<env id>`` (``maniskill:PickCube-v1``,
``maniskill:RecatCount-v1``); such a name is its own short name, is checked against
ManiSkill's registry when the env is built, and is its own display name.

Examples:
    >>> TASKS["count"].gym_id, TASKS["count"].label
    ('recat_rl/Count-v0', 'count (plant)')
    >>> task_class("count").__name__, task_class("sorting") is None
    ('CountEnv', True)
    >>> task_name("maniskill:PickCube-v1"), maniskill_id("maniskill:PickCube-v1")
    ('maniskill:PickCube-v1', 'PickCube-v1')
    >>> gym_id("sorting")
    Traceback (most recent call last):
    ...
    ValueError: task: unknown task 'sorting'; known tasks: ['count', 'pick_place', 'recall', 'timer'] or 'maniskill:<env id>'
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass

import gymnasium as gym


@dataclass(frozen=True)
class TaskEntry:
    """A Panda task in the registry: its gymnasium id, its class as ``"module:Class"`` (the
    gymnasium entry point) and its display name in tables and plots (the paper's task in
    brackets)."""

    gym_id: str
    entry_point: str
    label: str

    def load(self) -> type:
        """The task class (its module imported on first use)."""
        module, _, name = self.entry_point.partition(":")
        return getattr(importlib.import_module(module), name)


TASKS: dict[str, TaskEntry] = {
    "count": TaskEntry("recat_rl/Count-v0", "recat_rl.envs.count:CountEnv", "count (plant)"),
    "timer": TaskEntry("recat_rl/Timer-v0", "recat_rl.envs.timer:TimerEnv", "timer (pot timer)"),
    "recall": TaskEntry("recat_rl/Recall-v0", "recat_rl.envs.recall:RecallEnv", "recall (sponge)"),
    "pick_place": TaskEntry(
        "recat_rl/PickPlace-v0", "recat_rl.envs.pick_place:PickPlaceEnv", "pick_place"
    ),
}


MANISKILL_PREFIX = "maniskill:"


def is_maniskill(task: str) -> bool:
    """Whether ``task`` names a ManiSkill3 task (``maniskill:<env id>``)."""
    return isinstance(task, str) and task.startswith(MANISKILL_PREFIX)


def maniskill_id(task: str) -> str:
    """The ManiSkill env id of a ``maniskill:<env id>`` task name."""
    env_id = task[len(MANISKILL_PREFIX) :] if is_maniskill(task) else ""
    if not env_id:
        raise ValueError(
            f"task: expected 'maniskill:<env id>', e.g. 'maniskill:PickCube-v1', got {task!r}"
        )
    return env_id


def gym_id(task: str) -> str:
    """The gymnasium id of a short task name (or of an id, returned unchanged)."""
    if is_maniskill(task):
        return maniskill_id(task)
    name = _short_name(task)
    if name is None:
        raise ValueError(
            f"task: unknown task {task!r}; known tasks: {sorted(TASKS)} or 'maniskill:<env id>'"
        )
    return TASKS[name].gym_id


def task_name(task: str) -> str:
    """The short name of a task given by short name or gymnasium id."""
    if is_maniskill(task):
        return f"{MANISKILL_PREFIX}{maniskill_id(task)}"
    gym_id(task)  # a clear error for an unknown task
    return _short_name(task)


def _short_name(task: str) -> str | None:
    """The :data:`TASKS` key of a Panda task given by short name or gymnasium id, else None."""
    if task in TASKS:
        return task
    return next((name for name, entry in TASKS.items() if entry.gym_id == task), None)


def task_class(task: str) -> type | None:
    """The class of a task given by short name or gymnasium id: its :data:`TASKS` entry's, or
    for ``maniskill:<env id>`` the class ManiSkill registered under the id (this imports
    ManiSkill); ``None`` for a name that is no registered task."""
    if is_maniskill(task):
        from recat_rl.envs.maniskill.env import registered
        from recat_rl.envs.maniskill.env import task_class as maniskill_class

        env_id = maniskill_id(task)
        return maniskill_class(env_id) if registered(env_id) else None
    name = _short_name(task)
    return None if name is None else TASKS[name].load()


def register() -> None:
    """Register every task of :data:`TASKS` with gymnasium (idempotent)."""
    for entry in TASKS.values():
        if entry.gym_id not in gym.registry:
            gym.register(id=entry.gym_id, entry_point=entry.entry_point)
