"""PyBullet memory tasks with a Franka Panda: counting, interval timing, spatial recall and a
Markovian pick-and-place control, with scripted experts and TorchRL env factories.

Importing this package registers the gymnasium ids ``recat_rl/Count-v0``,
``recat_rl/Timer-v0``, ``recat_rl/Recall-v0`` and ``recat_rl/PickPlace-v0`` (when gymnasium
is installed). The task modules need PyBullet (the ``sim`` extra); modules of this package that
do not (e.g. ``cue_recall``) import without it. When PyBullet is installed it is imported here,
with the ``pybullet build time: ...`` line it prints (from C, to stderr) on every import sent to
``/dev/null``, so that no command prints it. ``make_env``, ``base_task`` and ``make_expert`` also serve ManiSkill3
tasks, named ``maniskill:<env id>`` (:mod:`recat_rl.envs.maniskill`, the ``maniskill`` extra).

Examples:
    >>> import gymnasium as gym
    >>> import recat_rl.envs
    >>> "recat_rl/Count-v0" in gym.registry
    True
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from typing import Any

_LAZY = {
    "TASKS": "recat_rl.envs.registry",
    "gym_id": "recat_rl.envs.registry",
    "register": "recat_rl.envs.registry",
    "TaskEnvFactory": "recat_rl.envs.torchrl_env",
}


def _import_pybullet_quietly() -> None:
    """Import pybullet with file descriptor 2 on ``/dev/null`` (its banner is a C fprintf)."""
    if "pybullet" in sys.modules or importlib.util.find_spec("pybullet") is None:
        return
    sys.stderr.flush()
    saved, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        importlib.import_module("pybullet")
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


_import_pybullet_quietly()

if importlib.util.find_spec("gymnasium") is not None:
    from recat_rl.envs.registry import register

    register()


def make_env(task: str, num_envs: int = 1, **options: Any):
    """A TorchRL env of ``task``: :func:`recat_rl.envs.torchrl_env.make_env` for the Panda
    tasks, :func:`recat_rl.envs.maniskill.env.make_env` for ``maniskill:<env id>``."""
    from recat_rl.envs.registry import is_maniskill, maniskill_id

    if is_maniskill(task):
        from recat_rl.envs.maniskill.env import make_env as make_maniskill

        return make_maniskill(maniskill_id(task), num_envs, **options)
    from recat_rl.envs.torchrl_env import make_env as make_panda

    return make_panda(task, num_envs, **options)


def base_task(env: Any) -> Any:
    """The task inside a single env from :func:`make_env`: the Panda task's gymnasium env, or
    the :class:`~recat_rl.envs.maniskill.env.ManiSkillEnv` (both have ``max_steps``)."""
    inner = env
    while hasattr(inner, "base_env"):
        inner = inner.base_env
    if type(inner).__name__ == "ManiSkillEnv":
        return inner
    from recat_rl.envs.torchrl_env import base_task as panda_task

    return panda_task(env)


def make_expert(env: Any, seed: int | None = None) -> Any:
    """The scripted expert of a task from :func:`base_task` (Panda or ManiSkill), after reset."""
    if type(env).__name__ == "ManiSkillEnv":
        from recat_rl.envs.maniskill.experts import make_expert as maniskill_expert

        return maniskill_expert(env, seed=seed)
    from recat_rl.envs.experts import make_expert as panda_expert

    return panda_expert(env, seed=seed)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'recat_rl.envs' has no attribute {name!r}")


__all__ = sorted([*_LAZY, "base_task", "make_env", "make_expert"])
