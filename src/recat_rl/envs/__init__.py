"""PyBullet memory tasks with a Franka Panda: counting, interval timing, spatial recall and a
Markovian pick-and-place control, with scripted experts and TorchRL env factories.

Importing this package registers the gymnasium ids ``recat_rl/Count-v0``,
``recat_rl/Timer-v0``, ``recat_rl/Recall-v0`` and ``recat_rl/PickPlace-v0``.

Examples:
    >>> import gymnasium as gym
    >>> import recat_rl.envs
    >>> "recat_rl/Count-v0" in gym.registry
    True
"""

from recat_rl.envs.experts import make_expert
from recat_rl.envs.registry import TASKS, gym_id, register
from recat_rl.envs.torchrl_env import TaskEnvFactory, base_task, make_env

register()

__all__ = ["TASKS", "TaskEnvFactory", "base_task", "gym_id", "make_env", "make_expert", "register"]
