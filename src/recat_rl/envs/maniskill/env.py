"""TorchRL environments of any registered ManiSkill3 task, with the VLA keys.

:class:`ManiSkillEnv` is an ``EnvBase`` around one ManiSkill env of ``num_envs`` parallel
scenes (TorchRL's ``GymWrapper`` takes ManiSkill's ``num_envs`` for a gymnasium vector env and
gets the batch size wrong). Its batch size is ``[]`` for one scene and ``[num_envs]`` otherwise.
Keys (TorchRL's VLA schema):

- ``("observation", "state")`` float32 ``[*B, D]``: with ``obs_mode="state"`` ManiSkill's flat
  state; with ``obs_mode="rgb"`` the concatenation of the flattened ``agent`` entries (joint
  positions and velocities) and ``extra`` entries of the observation, in ManiSkill's order (so
  the first 7 entries are the Panda's arm joints in both modes);
- ``("observation", "image", <camera>)`` uint8 ``[*B, 3, H, W]`` for each camera (``rgb``
  only; ``H = W = image_size`` when given, else the task's sensor size), named by the task's
  ``camera_keys`` mapping when it has one (ReCAT's tasks: ``side``, ``wrist``), else by
  ManiSkill's camera uid (e.g. ``base_camera``);
- ``"language_instruction"`` (non-tensor text): the task's ``instruction`` when it has one,
  else the ``instruction`` argument, else the task name in words (``"pick cube"``);
- ``"action"`` float32 ``[*B, A]`` in the controller's box (``control_mode``);
- ``"reward"`` ``[*B, 1]``, ``"terminated"`` (ManiSkill's success or fail), ``"truncated"``
  (its time limit, ``max_steps``), ``"done"``; ``"success"`` and the task's ``stage_fields``
  (ReCAT's tasks) from ``info``, ``[*B, 1]``, at reset and at every step.

``reset(seed=...)`` (or ``set_seed``) seeds ManiSkill's episode RNG; a reset with a
``"_reset"`` mask resets only those scenes (``options={"env_idx": ...}``).

:func:`make_env` returns this env (one process; on CUDA ``num_envs`` scenes simulated with
``physx_cuda``) or, on CPU with ``num_envs > 1``, a ``ParallelEnv`` (``SerialEnv`` with
``serial=True``) of one-scene envs, since ManiSkill's CPU simulation holds one scene per
process; then ``InitTracker`` (``"is_init"``) and ``StepCounter``.

Examples:
    >>> env = make_env("PickCube-v1", obs_mode="state")
    >>> td = env.reset(seed=0)
    >>> td["observation", "state"].shape, td["language_instruction"]
    (torch.Size([42]), 'pick cube')
    >>> env.rand_step(td)["next", "success"].shape
    torch.Size([1])
    >>> env.close()
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import (
    EnvBase,
    InitTracker,
    ParallelEnv,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)

from recat_rl.envs.maniskill._vulkan import backends, configure_vulkan
from recat_rl.keys import INSTRUCTION, STATE, image

OBS_MODES = ("state", "rgb")
_DTYPES = {bool: torch.bool, int: torch.int64, float: torch.float32}


def import_maniskill() -> None:
    """Import ManiSkill (registering its tasks and ReCAT's) with the Vulkan device chosen."""
    configure_vulkan()
    import mani_skill.envs  # noqa: F401  (registers ManiSkill's tasks)

    import recat_rl.envs.maniskill.tasks  # noqa: F401  (registers ReCAT's tasks)


def registered(env_id: str) -> bool:
    """Whether ``env_id`` is a registered ManiSkill task."""
    import_maniskill()
    from mani_skill.utils.registration import REGISTERED_ENVS

    return env_id in REGISTERED_ENVS


def check_env_id(env_id: str) -> None:
    """Raise a ``ValueError`` naming ``env_id`` when it is not a registered ManiSkill task."""
    if not isinstance(env_id, str) or not registered(env_id):
        from mani_skill.utils.registration import REGISTERED_ENVS

        raise ValueError(
            f"env_id: {env_id!r} is not a registered ManiSkill task; e.g. PickCube-v1, "
            f"RecatCount-v1 ({len(REGISTERED_ENVS)} registered)"
        )


def task_class(env_id: str) -> type:
    """The task class registered as ``env_id``."""
    check_env_id(env_id)
    from mani_skill.utils.registration import REGISTERED_ENVS

    return REGISTERED_ENVS[env_id].cls


def default_instruction(env_id: str) -> str:
    """The task name in words: ``"PegInsertionSide-v1" -> "peg insertion side"``."""
    name = env_id.split("-")[0]
    return " ".join(w.lower() for w in re.findall(r"[A-Z][a-z0-9]*|[a-z0-9]+", name))


def control_hz(options: dict[str, Any]) -> float:
    """The control rate (Hz) of envs built with ``options`` (ManiSkill's ``sim_config``
    ``control_freq``, else its default, 20 Hz)."""
    from mani_skill.utils.structs.types import SimConfig

    return float(
        dict(options.get("sim_config") or {}).get("control_freq", SimConfig().control_freq)
    )


def _flat(x: torch.Tensor, n: int) -> torch.Tensor:
    return x.reshape(n, -1).to(torch.float32)


class ManiSkillEnv(EnvBase):
    """A TorchRL env of one ManiSkill task (see the module docstring for the keys)."""

    def __init__(
        self,
        env_id: str,
        *,
        obs_mode: str = "state",
        num_envs: int = 1,
        device: str | torch.device = "cpu",
        image_size: int | None = None,
        control_mode: str | None = None,
        max_steps: int | None = None,
        instruction: str | None = None,
        **kwargs: Any,
    ) -> None:
        check_env_id(env_id)
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode: expected one of {OBS_MODES}, got {obs_mode!r}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs: expected a positive int, got {num_envs!r}")
        if image_size is not None and (not isinstance(image_size, int) or image_size < 8):
            raise ValueError(f"image_size: expected an int >= 8 or None, got {image_size!r}")
        if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
            raise ValueError(f"max_steps: expected a positive int or None, got {max_steps!r}")
        sim_backend, render_backend = backends(device)
        if num_envs > 1 and sim_backend == "physx_cpu":
            raise ValueError(
                f"num_envs: ManiSkill's CPU simulation holds one scene per process, got "
                f"num_envs={num_envs} on {device}; use make_env (a ParallelEnv) or a CUDA device"
            )
        options: dict[str, Any] = dict(kwargs)
        if image_size is not None:
            options["sensor_configs"] = {"width": image_size, "height": image_size}
        if control_mode is not None:
            options["control_mode"] = control_mode
        cls = task_class(env_id)
        if getattr(cls, "takes_instruction", False):
            options["instruction"] = instruction
            if max_steps is None:
                max_steps = cls.step_limit(instruction)
        if max_steps is not None:
            options["max_episode_steps"] = max_steps
        self.env_id, self.obs_mode, self.num_envs = env_id, obs_mode, num_envs
        self._env = gym.make(
            env_id,
            obs_mode=obs_mode,
            num_envs=num_envs,
            sim_backend=sim_backend,
            render_backend=render_backend,
            **options,
        )
        base = self._env.unwrapped
        self.max_steps = int(self._env._max_episode_steps or 0) or None
        self.control_hz = float(base.control_freq)
        self.stage_fields: dict[str, type] = dict(getattr(base, "stage_fields", {}))
        self.camera_keys: dict[str, str] = dict(getattr(base, "camera_keys", {}))
        self.instruction = getattr(base, "instruction", None) or (
            instruction or default_instruction(env_id)
        )
        super().__init__(
            device=base.device, batch_size=torch.Size([] if num_envs == 1 else [num_envs])
        )
        self._seed: int | None = None
        obs, info = self._env.reset(seed=0)
        self._make_specs(obs, info)

    @property
    def unwrapped(self) -> Any:
        """The ManiSkill task (``mani_skill.envs.sapien_env.BaseEnv``)."""
        return self._env.unwrapped

    # -- specs ----------------------------------------------------------------------------------
    def _make_specs(self, obs, info) -> None:
        shape = self.batch_size
        out = self._observation(obs, info)
        specs: dict[str, Any] = {}
        for key, value in out.items(include_nested=True, leaves_only=True):
            if key == INSTRUCTION:
                continue
            if value.dtype == torch.uint8:
                specs[key] = Bounded(0, 255, value.shape, dtype=torch.uint8, device=self.device)
            elif value.dtype == torch.bool:
                specs[key] = Binary(1, value.shape, dtype=torch.bool, device=self.device)
            else:
                specs[key] = Unbounded(value.shape, dtype=value.dtype, device=self.device)
        obs_spec = Composite(shape=shape, device=self.device)
        for key, spec in specs.items():
            obs_spec[key] = spec
        obs_spec[INSTRUCTION] = NonTensor(
            shape=shape, device=self.device, example_data=self.instruction
        )
        self.observation_spec = obs_spec
        space = self._env.unwrapped.single_action_space
        self.action_spec = Bounded(
            torch.as_tensor(space.low, dtype=torch.float32),
            torch.as_tensor(space.high, dtype=torch.float32),
            (*shape, *space.shape),
            dtype=torch.float32,
            device=self.device,
        )
        self.reward_spec = Unbounded((*shape, 1), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            {
                k: Binary(1, (*shape, 1), dtype=torch.bool, device=self.device)
                for k in ("done", "terminated", "truncated")
            },
            shape=shape,
            device=self.device,
        )

    # -- conversion -----------------------------------------------------------------------------
    def _unbatch(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.device)
        return x.squeeze(0) if self.num_envs == 1 else x

    def _observation(self, obs, info: dict) -> TensorDict:
        n = self.num_envs
        if self.obs_mode == "state":
            state = _flat(obs, n)
            images = {}
        else:
            parts = [_flat(v, n) for group in ("agent", "extra") for v in obs[group].values()]
            state = torch.cat(parts, dim=-1)
            images = {
                self.camera_keys.get(cam, cam): data["rgb"][..., :3].permute(0, 3, 1, 2)
                for cam, data in obs["sensor_data"].items()
            }
        out = TensorDict({}, batch_size=self.batch_size, device=self.device)
        out.set(STATE, self._unbatch(state))
        for cam, img in images.items():
            out.set(image(cam), self._unbatch(img.contiguous()))
        fields = {**self.stage_fields, "success": bool}
        for name, kind in fields.items():
            value = torch.as_tensor(info.get(name, False)).reshape(n, 1)
            out.set(name, self._unbatch(value.to(_DTYPES[kind])))
        out.set_non_tensor(INSTRUCTION, self.instruction)
        return out

    # -- EnvBase hooks --------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        seed = kwargs.pop("seed", None)
        if kwargs:
            raise ValueError(f"reset: unknown keyword arguments {sorted(kwargs)}; expected seed")
        if seed is None:
            seed, self._seed = self._seed, None
        options = {}
        if tensordict is not None and "_reset" in tensordict.keys() and self.num_envs > 1:
            mask = tensordict.get("_reset").reshape(self.num_envs)
            options["env_idx"] = mask.nonzero().squeeze(-1).to(self.unwrapped.device)
        obs, info = self._env.reset(seed=seed, options=options)
        return self._observation(obs, info)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").to(self.unwrapped.device)
        obs, reward, terminated, truncated, info = self._env.step(action)
        out = self._observation(obs, info)
        n = self.num_envs
        terminated = torch.as_tensor(terminated).reshape(n, 1).bool()
        truncated = torch.as_tensor(truncated).reshape(n, 1).bool()
        out.set("reward", self._unbatch(torch.as_tensor(reward).reshape(n, 1).float()))
        out.set("terminated", self._unbatch(terminated))
        out.set("truncated", self._unbatch(truncated))
        out.set("done", self._unbatch(terminated | truncated))
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._seed = seed

    def close(self, *, raise_if_closed: bool = True) -> None:
        if getattr(self, "_env", None) is not None:
            self._env.close()
            self._env = None
        super().close(raise_if_closed=raise_if_closed)


@dataclass
class ManiSkillEnvFactory:
    """Picklable factory of one :class:`ManiSkillEnv` (for ``ParallelEnv`` workers)."""

    env_id: str
    options: dict[str, Any] = field(default_factory=dict)

    def __call__(self) -> ManiSkillEnv:
        return ManiSkillEnv(self.env_id, **self.options)


def make_env(
    env_id: str,
    num_envs: int = 1,
    *,
    obs_mode: str | None = None,
    device: str | torch.device | None = None,
    serial: bool = False,
    seed: int | None = None,
    render_images: bool = True,
    **options: Any,
) -> EnvBase:
    """A TorchRL env of the ManiSkill task ``env_id`` with ``num_envs`` scenes.

    ``obs_mode``: ``"state"`` or ``"rgb"`` (default: ``"rgb"`` when ``render_images``, else
    ``"state"``). ``device``: where to simulate (default: CUDA when available, else CPU).
    ``options`` go to :class:`ManiSkillEnv` (``image_size``, ``control_mode``, ``max_steps``,
    ``instruction``, and ManiSkill's own ``gym.make`` arguments such as ``reward_mode``).
    """
    check_env_id(env_id)
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"num_envs: expected a positive int, got {num_envs!r}")
    obs_mode = obs_mode or ("rgb" if render_images else "state")
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    common = {"obs_mode": obs_mode, "device": device, **options}
    if device.type == "cuda" or num_envs == 1:
        env = TransformedEnv(ManiSkillEnv(env_id, num_envs=num_envs, **common))
    else:
        batched = SerialEnv if serial else ParallelEnv
        env = TransformedEnv(batched(num_envs, ManiSkillEnvFactory(env_id, common)))
    env.append_transform(InitTracker())
    env.append_transform(StepCounter())
    if seed is not None:
        env.set_seed(seed)
    return env
