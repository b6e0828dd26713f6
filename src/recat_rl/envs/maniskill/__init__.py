"""ManiSkill3 tasks as TorchRL environments: any registered ManiSkill task (``PickCube-v1`` ...)
and ReCAT's memory tasks built with ManiSkill (``RecatCount-v1``, ``RecatTimer-v1``,
``RecatRecall-v1``), with scripted experts.

Needs the ``maniskill`` extra and a Vulkan device (on a CPU machine Mesa's lavapipe, see
``scripts/install_lavapipe.sh``). Nothing here imports ManiSkill until it is used.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "ManiSkillEnv": "recat_rl.envs.maniskill.env",
    "make_env": "recat_rl.envs.maniskill.env",
    "make_expert": "recat_rl.envs.maniskill.experts",
    "TASKS": "recat_rl.envs.maniskill.tasks",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'recat_rl.envs.maniskill' has no attribute {name!r}")


__all__ = sorted(_LAZY)
