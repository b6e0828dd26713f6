"""PyBullet memory tasks with a Franka Panda: counting, interval timing, spatial recall and a
Markovian pick-and-place control, with scripted experts and TorchRL env factories.

Importing this package registers the gymnasium ids ``recat_rl/Count-v0``,
``recat_rl/Timer-v0``, ``recat_rl/Recall-v0`` and ``recat_rl/PickPlace-v0`` (when gymnasium
is installed). PyBullet is imported only when a task is used (``make_env``, ``make_expert``,
the task modules), so modules of this package that do not need it (e.g. ``cue_recall``) import
without the ``sim`` extra.

Examples:
    >>> import gymnasium as gym
    >>> import recat_rl.envs
    >>> "recat_rl/Count-v0" in gym.registry
    True
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

_LAZY = {
    "TASKS": "recat_rl.envs.registry",
    "gym_id": "recat_rl.envs.registry",
    "register": "recat_rl.envs.registry",
    "make_env": "recat_rl.envs.torchrl_env",
    "TaskEnvFactory": "recat_rl.envs.torchrl_env",
    "base_task": "recat_rl.envs.torchrl_env",
    "make_expert": "recat_rl.envs.experts",
}

if importlib.util.find_spec("gymnasium") is not None:
    from recat_rl.envs.registry import register

    register()


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'recat_rl.envs' has no attribute {name!r}")


__all__ = sorted(_LAZY)
