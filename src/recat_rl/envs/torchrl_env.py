"""TorchRL environments of the Panda tasks.

``make_env(task, num_envs)`` returns a ``TransformedEnv`` around a ``GymEnv`` (one env) or a
``ParallelEnv`` / ``SerialEnv`` of them, with ``InitTracker`` (``"is_init"``) and
``StepCounter`` (``"step_count"``). Keys follow TorchRL's VLA schema:
``("observation", "image", "side" | "wrist")`` uint8 ``[*B, 3, H, W]``,
``("observation", "state")`` float32 ``[*B, 8]``, ``"language_instruction"`` (non-tensor text),
``"action"`` float32 ``[*B, 8]``; every step also carries the task's stage fields and
``"success"`` (from ``info``, shape ``[*B, 1]``) next to ``"reward"`` / ``"done"``. With
``video_size`` every step also carries ``"video_frame"`` (non-tensor): the render camera of the
episodes reset with ``options={"record": True}``, else ``None`` (see
:mod:`recat_rl.envs.recording`).

The sub-env factory :class:`TaskEnvFactory` is a picklable dataclass, so ``ParallelEnv`` and
TorchRL's multi-process collectors can rebuild envs in worker processes.

Examples:
    >>> env = make_env("count", image_size=32, render_images=False)
    >>> td = env.reset()
    >>> td["observation", "image", "side"].shape, td["observation", "state"].dtype
    (torch.Size([3, 32, 32]), torch.float32)
    >>> td["language_instruction"][:22]
    'transfer two scoops of'
    >>> env.close()
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import (
    EnvBase,
    GymEnv,
    GymWrapper,
    InitTracker,
    ParallelEnv,
    RenameTransform,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.gym_like import default_info_dict_reader

from recat_rl.envs.recording import FrameInfoReader, RecordFrames, check_video_size
from recat_rl.envs.registry import gym_id, register
from recat_rl.keys import STATE

_NUMPY = {torch.bool: np.bool_, torch.int64: np.int64, torch.float32: np.float32}


def _info_spec(stage_fields: dict[str, type]) -> Composite:
    specs = {}
    for name, kind in {**stage_fields, "success": bool}.items():
        if kind is bool:
            specs[name] = Binary(1, shape=(1,), dtype=torch.bool)
        elif kind is int:
            specs[name] = Unbounded((1,), dtype=torch.int64)
        else:
            specs[name] = Unbounded((1,), dtype=torch.float32)
    return Composite(specs)


class StageInfoReader(default_info_dict_reader):
    """Reads the plain-Python stage fields of ``info`` as ``[1]`` tensors (TED convention)."""

    def __call__(self, info_dict: dict[str, Any], tensordict):
        converted = {
            k: np.asarray([v], dtype=_NUMPY[self.info_spec[k].dtype])
            for k, v in info_dict.items()
            if k in self.info_spec.keys()
        }
        return super().__call__(converted, tensordict)


@dataclass
class TaskEnvFactory:
    """Picklable factory of one ``GymEnv`` of a task, with the info reader of its stage fields
    (and, with ``video_size``, the task wrapped in :class:`~recat_rl.envs.recording.RecordFrames`
    with its frame reader)."""

    task: str
    options: dict[str, Any] = field(default_factory=dict)
    video_size: int | None = None

    def __call__(self) -> TransformedEnv:
        register()
        if self.video_size is None:
            env = GymEnv(gym_id(self.task), **self.options)
        else:
            # gym.make as GymEnv calls it (GymEnv's default: no passive env checker)
            task = gym.make(gym_id(self.task), disable_env_checker=True, **self.options)
            env = GymWrapper(RecordFrames(task, self.video_size))
            env.set_info_dict_reader(FrameInfoReader())
        stage_fields = env._env.unwrapped.stage_fields
        keys = [*stage_fields, "success"]
        env.set_info_dict_reader(StageInfoReader(keys, spec=_info_spec(stage_fields)))
        proprio = ("observation", "proprio")
        return TransformedEnv(env, RenameTransform([proprio], [STATE], create_copy=False))


def make_env(
    task: str,
    num_envs: int = 1,
    *,
    serial: bool = False,
    seed: int | None = None,
    video_size: int | None = None,
    **options: Any,
) -> EnvBase:
    """A TorchRL env of ``task`` (short name or gym id) with ``num_envs`` sub-envs.

    ``options`` go to the task's constructor (``instruction``, ``image_size`` (default 64),
    ``render_images``, ``control_hz``, ``max_steps``). ``num_envs > 1`` builds a
    ``ParallelEnv`` (one process per sub-env) or, with ``serial=True``, a ``SerialEnv``.
    ``video_size`` (px) adds the render camera of recorded episodes (module docstring).
    """
    gym_id(task)  # unknown names fail here, listing the known ones
    if not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs: expected a positive int, got {num_envs!r}")
    if video_size is not None:
        check_video_size(video_size)
    factory = TaskEnvFactory(task, dict(options), video_size)
    if num_envs == 1:
        env = factory()
    else:
        batched = SerialEnv if serial else ParallelEnv
        env = TransformedEnv(batched(num_envs, factory))
    env.append_transform(InitTracker())
    env.append_transform(StepCounter())
    if seed is not None:
        env.set_seed(seed)
    return env


def base_task(env: EnvBase) -> gym.Env:
    """The task's gymnasium env inside a single (non-batched) env from :func:`make_env`."""
    inner = env
    while isinstance(inner, TransformedEnv):
        inner = inner.base_env
    if not isinstance(inner, GymWrapper):
        raise ValueError(f"env: expected a single-env GymEnv from make_env, got {type(inner)}")
    return inner._env.unwrapped
