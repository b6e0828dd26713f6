"""Task names, gymnasium ids and registration.

Short names (for :func:`recat_rl.envs.make_env`) map to gymnasium ids registered under the
``recat_rl/`` namespace when :mod:`recat_rl.envs` is imported. ManiSkill3 tasks are named
``maniskill:<env id>`` (``maniskill:PickCube-v1``, ``maniskill:RecatCount-v1``); such a name
is its own short name and is checked against ManiSkill's registry when the env is built.

Examples:
    >>> TASKS["count"]
    'recat_rl/Count-v0'
    >>> task_name("maniskill:PickCube-v1"), maniskill_id("maniskill:PickCube-v1")
    ('maniskill:PickCube-v1', 'PickCube-v1')
    >>> gym_id("sorting")
    Traceback (most recent call last):
    ...
    ValueError: task: unknown task 'sorting'; known tasks: ['count', 'pick_place', 'recall', 'timer'] or 'maniskill:<env id>'
"""

from __future__ import annotations

import gymnasium as gym

TASKS: dict[str, str] = {
    "count": "recat_rl/Count-v0",
    "timer": "recat_rl/Timer-v0",
    "recall": "recat_rl/Recall-v0",
    "pick_place": "recat_rl/PickPlace-v0",
}
ENTRY_POINTS: dict[str, str] = {
    "count": "recat_rl.envs.count:CountEnv",
    "timer": "recat_rl.envs.timer:TimerEnv",
    "recall": "recat_rl.envs.recall:RecallEnv",
    "pick_place": "recat_rl.envs.pick_place:PickPlaceEnv",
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
    if task in TASKS:
        return TASKS[task]
    if task in TASKS.values():
        return task
    raise ValueError(
        f"task: unknown task {task!r}; known tasks: {sorted(TASKS)} or 'maniskill:<env id>'"
    )


def task_name(task: str) -> str:
    """The short name of a task given by short name or gymnasium id."""
    if is_maniskill(task):
        return f"{MANISKILL_PREFIX}{maniskill_id(task)}"
    ident = gym_id(task)
    return next(name for name, i in TASKS.items() if i == ident)


def register() -> None:
    """Register every task with gymnasium (idempotent)."""
    for name, ident in TASKS.items():
        if ident not in gym.registry:
            gym.register(id=ident, entry_point=ENTRY_POINTS[name])
