"""The scripted expert of a task as a TorchRL policy module (a reference row for evaluation).

The experts of :mod:`recat_rl.envs.experts` plan from privileged simulator state, so the
policy must see the task envs themselves: :meth:`ExpertPolicy.bind_env` takes an env from
:func:`recat_rl.envs.make_env` whose sub-envs live in this process (``num_envs=1``, or
``num_envs > 1`` with ``serial=True``; a ``ParallelEnv`` keeps them in worker processes and is
refused). :func:`~recat_rl.evaluation.rollout.run_episodes` calls ``bind_env`` on any policy
that has it, right after the first reset.

At every row whose ``"is_init"`` is true the policy plans a new expert for that row's episode,
seeded with the episode's reset seed (``np_random_seed`` of the task env), so an episode gets
the same plan however the envs are batched; then every row emits its expert's next action as
``"action"`` float32 ``[*B, 8]``.

Examples:
    >>> from recat_rl.envs import make_env
    >>> env = make_env("count", image_size=16, render_images=False)
    >>> td = env.reset(seed=3)
    >>> policy = ExpertPolicy()
    >>> policy.bind_env(env)
    >>> policy(td)["action"].shape
    torch.Size([8])
    >>> env.close()
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, GymWrapper, SerialEnv, TransformedEnv

from recat_rl import keys
from recat_rl.envs import base_task, make_expert
from recat_rl.envs.base import PandaTaskEnv
from recat_rl.envs.experts import ScriptedExpert


def task_envs(env: EnvBase) -> list[PandaTaskEnv]:
    """The task (gymnasium) envs of each row of ``env``, in row order; they must be in-process."""
    inner = env
    while isinstance(inner, TransformedEnv):
        inner = inner.base_env
    if isinstance(inner, GymWrapper):
        return [base_task(env)]
    if isinstance(inner, SerialEnv):
        if getattr(inner, "_envs", None) is None:
            raise ValueError("env: reset the SerialEnv once before binding (its envs start lazily)")
        return [base_task(e) for e in inner._envs]
    raise ValueError(
        f"env: the scripted expert needs the task envs in this process (make_env with "
        f"num_envs=1 or serial=True), got {type(inner).__name__}"
    )


class ExpertPolicy(TensorDictModuleBase):
    """The task's scripted expert, one per row, as a policy (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__()
        self.in_keys = [keys.IS_INIT]
        self.out_keys = [keys.ACTION]
        self._tasks: list[PandaTaskEnv] | None = None
        self._experts: list[ScriptedExpert | None] = []

    def bind_env(self, env: EnvBase) -> None:
        """Attach the policy to the rows of ``env`` (after its first reset)."""
        self._tasks = task_envs(env)
        self._experts = [None] * len(self._tasks)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._tasks is None:
            raise ValueError("ExpertPolicy: call bind_env(env) before stepping")
        is_init = tensordict.get(keys.IS_INIT).reshape(-1)
        if is_init.shape[0] != len(self._tasks):
            raise ValueError(
                f"tensordict: expected {len(self._tasks)} rows of 'is_init' (the bound env), "
                f"got {is_init.shape[0]}"
            )
        actions = []
        for row, task in enumerate(self._tasks):
            if bool(is_init[row]) or self._experts[row] is None:
                self._experts[row] = make_expert(task, seed=task.np_random_seed)
            actions.append(torch.from_numpy(self._experts[row].act()))
        action = torch.stack(actions).reshape(*tensordict.batch_size, -1)
        return tensordict.set(keys.ACTION, action)
