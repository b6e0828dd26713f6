"""Evaluation rollouts of a TorchRL policy on a Panda task in batched envs.

:func:`run_episodes` runs ``episodes`` rollouts on ``make_env(task, num_envs=W)`` (a
``ParallelEnv`` of ``W = min(num_envs, episodes)`` worker processes, or a ``SerialEnv`` with
``serial=True``; one plain env when ``W == 1``), with the policy's primers appended. Protocol:

- Episode ``i`` starts from the reset seed ``seed + i`` (a randomized layout):
  ``make_env(task).reset(seed=seed + i)`` reproduces its start. With ``instructions`` (several
  variants of a Panda task, e.g. one, two and three scoops) episode ``i`` is reset with
  ``options={"instruction": instructions[i % n]}``; every result records the instruction the
  env gave the policy (its ``"language_instruction"`` after the reset). Each sub-env runs one episode
  at a time; when it ends (``"done"``), that sub-env alone is reset with the next episode's
  seed (``_reset`` mask + per-worker ``seed`` reset kwargs) while the others go on, and a
  sub-env with no episode left is no longer stepped (``_step`` mask).
- The policy runs in sequential mode (``set_recurrent_mode(False)``), in eval mode, under
  ``torch.no_grad()``, on its own device (the tensordict moves there and back), and always
  sees a batch of ``[W]`` rows (a single env's tensordict is unsqueezed to ``[1]``); the torch RNG
  is seeded with ``seed`` inside a forked RNG state (the caller's RNG is left as it was) and
  ``policy.seed(seed)`` is called when the policy has it. With the same arguments a run gives
  the same results; a stochastic policy's noise is drawn for the whole batch, so an episode's
  outcome can depend on ``num_envs``, the scripted expert's cannot.
- Latency: the wall time of every policy call (synchronized on CUDA), one call per control
  step for all rows; each episode keeps the times of the calls that produced its actions.
- Result of an episode: ``"success"`` and the task's stage fields read from
  ``("next", <field>)`` at its last step, ``"terminated"`` / ``"truncated"``, its length.
- Smoothness: the joint velocities are finite differences of the measured joint positions,
  ``v_t = (q_{t+1} - q_t) * control_hz`` with ``q = ("observation", "state")[..., :7]`` (the
  tasks' proprioception carries no velocities), scored with
  :func:`~recat_rl.evaluation.metrics.joint_sparc`.
- Peak memory: on CPU the high-water mark of this process's resident set size
  (``resource.getrusage``, since the process started: it cannot be reset, and the env
  workers are separate processes); on CUDA ``torch.cuda.max_memory_allocated`` since the
  start of the run.
- Video: the first ``record_video`` episodes are reset with ``options={"record": True}`` and
  their frames kept, from the reset frame on, as ``[T + 1, H, W, 3]`` uint8, with the stage
  fields and ``"success"`` at each frame (``frame_stages``, for the overlay of
  :func:`~recat_rl.evaluation.media.annotate`): on the Panda tasks the render camera
  (``"video_frame"``, ``H = W = video_size``, see :mod:`recat_rl.envs.recording`; no other
  episode renders it), on ManiSkill the policy's side camera (needs rendered images).

A policy that plans from the simulator (:class:`~recat_rl.evaluation.expert.ExpertPolicy`)
defines ``bind_env(env)``, called once after the first reset.

Examples:
    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> still = TensorDictModule(lambda s: s.clone(), [("observation", "state")], ["action"])
    >>> results = run_episodes(still, "pick_place", episodes=2, num_envs=1, max_steps=3,
    ...                        env_options={"image_size": 16, "render_images": False})
    >>> [(r.seed, r.length, r.success, r.truncated) for r in results]
    [(0, 3, False, True), (1, 3, False, True)]
"""

from __future__ import annotations

import inspect
import math
import resource
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import EnvBase, TensorDictPrimer
from torchrl.modules import set_recurrent_mode
from torchrl.modules.utils import get_primers_from_module

from recat_rl import keys
from recat_rl.envs import make_env
from recat_rl.envs.base import PandaTaskEnv
from recat_rl.envs.recording import VIDEO_FRAME, check_video_size
from recat_rl.envs.registry import TASKS, is_maniskill, task_class, task_name
from recat_rl.evaluation.metrics import joint_sparc

SIDE = keys.image("side")
ARM_JOINTS = 7


@dataclass
class EpisodeResult:
    """The outcome of one evaluation episode (see the module docstring for how it is measured).

    ``stages`` holds the task's stage fields at the last step (plain ``bool`` / ``int`` /
    ``float``), ``sparc`` the mean joint SPARC (``nan`` when no joint moved or the episode is
    shorter than 2 steps), ``latency_s`` the policy-call time of each step; for recorded
    episodes (else ``None``) ``frames`` the video frames and ``frame_stages`` the stage fields
    and ``"success"`` at each of them; ``video`` the path of its mp4 once written.
    """

    task: str
    episode: int
    seed: int
    success: bool
    stages: dict[str, bool | int | float]
    length: int
    terminated: bool
    truncated: bool
    sparc: float
    instruction: str
    peak_memory_mb: float
    memory_kind: str
    latency_s: list[float] = field(default_factory=list, repr=False)
    frames: np.ndarray | None = field(default=None, repr=False)
    frame_stages: list[dict[str, bool | int | float]] | None = field(default=None, repr=False)
    video: str | None = None


@dataclass
class _Running:
    """Book-keeping of the episode a sub-env is running."""

    episode: int
    seed: int
    record: bool
    instruction: str = ""
    joints: list[np.ndarray] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    frame_stages: list[dict[str, bool | int | float]] = field(default_factory=list)
    latency_s: list[float] = field(default_factory=list)

    def observe(self, td: TensorDictBase, fields: dict[str, type]) -> None:
        self.joints.append(td.get(keys.STATE)[:ARM_JOINTS].double().numpy())
        if not self.record:
            return
        if VIDEO_FRAME in td.keys():
            self.frames.append(np.asarray(td.get_non_tensor(VIDEO_FRAME)))
        else:
            self.frames.append(td.get(SIDE).permute(1, 2, 0).numpy().copy())
        self.frame_stages.append(_stages(td, {**fields, "success": bool}))


def _stages(td: TensorDictBase, fields: dict[str, type]) -> dict[str, bool | int | float]:
    return {name: kind(td.get(name).item()) for name, kind in fields.items()}


def stage_fields(task: str) -> dict[str, type]:
    """The stage fields (name -> type) that ``task`` reports in ``info`` (its class's)."""
    cls = task_class(task)
    if cls is None:
        raise ValueError(f"task: {task!r} is no registered task; expected one of {list(TASKS)}")
    return dict(getattr(cls, "stage_fields", {}))


def control_hz(options: dict[str, Any], task: str | None = None) -> float:
    """The control rate (Hz) of envs of ``task`` built with ``options`` (the tasks' default if
    not set)."""
    if task is not None and is_maniskill(task):
        from recat_rl.envs.maniskill.env import control_hz as maniskill_hz

        return maniskill_hz(options)
    default = inspect.signature(PandaTaskEnv.__init__).parameters["control_hz"].default
    return float(options.get("control_hz", default))


def _device(policy: Any) -> torch.device:
    if isinstance(policy, nn.Module):
        for tensor in [*policy.parameters(), *policy.buffers()]:
            return tensor.device
    return torch.device("cpu")


def _primer(policy: Any) -> TensorDictPrimer | None:
    if callable(getattr(policy, "make_tensordict_primer", None)):
        return policy.make_tensordict_primer()
    if isinstance(policy, nn.Module):
        with warnings.catch_warnings():  # a stateless policy has no primers: nothing to say
            warnings.filterwarnings("ignore", "No primers found", UserWarning)
            return get_primers_from_module(policy)
    return None


def _peak_memory(device: torch.device) -> tuple[float, str]:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20, "cuda"
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return rss / (2**20 if sys.platform == "darwin" else 2**10), "rss"


def _check_int(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name}: expected an int >= {low}, got {value!r}")


def _check_instructions(
    instructions: Sequence[str] | None, task: str, env_options: dict[str, Any]
) -> tuple[str, ...]:
    """``instructions`` as a tuple (``()`` for ``None``) of non-empty strings (the env parses
    them at reset); they need a Panda task and exclude ``env_options["instruction"]``."""
    if instructions is None:
        return ()
    if isinstance(instructions, str) or not all(
        isinstance(i, str) and i.strip() for i in instructions
    ):
        raise ValueError(
            f"instructions: expected a sequence of non-empty strings, got {instructions!r}"
        )
    if is_maniskill(task) and instructions:
        raise ValueError(
            f"instructions: {task} takes its instruction when built (env_options "
            "instruction); instructions that change per episode need a Panda task"
        )
    if instructions and "instruction" in env_options:
        raise ValueError("instructions: given together with env_options['instruction']")
    return tuple(instructions)


def _env_options(
    env_options: dict[str, Any] | None,
    max_steps: int | None,
    record_video: int,
    video_size: int,
    task: str,
) -> dict[str, Any]:
    options = dict(env_options or {})
    for name in ("seed", "video_size"):
        if name in options:
            raise ValueError(f"env_options: {name!r} is set by run_episodes (use its argument)")
    if max_steps is not None:
        _check_int("max_steps", max_steps, 1)
        if "max_steps" in options:
            raise ValueError("max_steps: given both as an argument and in env_options")
        options["max_steps"] = max_steps
    check_video_size(video_size)
    if not record_video:
        return options
    if not is_maniskill(task):
        options["video_size"] = video_size
    elif options.get("render_images", True) is False:
        raise ValueError(
            "record_video: ManiSkill videos show the side camera, which needs rendered images "
            "(env_options render_images=True)"
        )
    return options


def _finish(
    task: str, run: _Running, last: TensorDictBase, fields: dict[str, type], hz: float, device
) -> EpisodeResult:
    stages = _stages(last, fields)
    joints = np.stack(run.joints)
    score = joint_sparc(np.diff(joints, axis=0) * hz, 1.0 / hz) if len(joints) > 2 else math.nan
    memory, kind = _peak_memory(device)
    return EpisodeResult(
        task=task,
        episode=run.episode,
        seed=run.seed,
        success=bool(last.get("success").item()),
        stages=stages,
        length=len(run.joints) - 1,
        terminated=bool(last.get("terminated").item()),
        truncated=bool(last.get("truncated").item()),
        sparc=score,
        instruction=run.instruction,
        peak_memory_mb=memory,
        memory_kind=kind,
        latency_s=run.latency_s,
        frames=np.stack(run.frames) if run.record else None,
        frame_stages=run.frame_stages if run.record else None,
    )


def run_episodes(
    policy: Any,
    task: str,
    *,
    episodes: int = 20,
    num_envs: int = 4,
    seed: int = 0,
    env_options: dict[str, Any] | None = None,
    record_video: int = 0,
    video_size: int = 256,
    max_steps: int | None = None,
    serial: bool = False,
    instructions: Sequence[str] | None = None,
) -> list[EpisodeResult]:
    """Roll ``policy`` out for ``episodes`` episodes of ``task``; results in episode order.

    ``policy`` is a TorchRL policy (a TensorDict module, or any callable tensordict ->
    tensordict) that writes ``"action"``; its primers come from ``make_tensordict_primer()``
    when it has one, else from :func:`torchrl.modules.utils.get_primers_from_module`.
    ``env_options`` go to :func:`~recat_rl.envs.make_env` (``image_size``, ``render_images``,
    ``instruction``, ``control_hz`` ...); ``max_steps`` overrides the task's episode limit;
    ``video_size`` is the size (px) of the render camera of the ``record_video`` first episodes,
    independent of the policy's ``image_size``; ``instructions`` cycle over the episodes. See
    the module docstring for the protocol and how each field is measured.
    """
    _check_int("episodes", episodes, 1)
    _check_int("num_envs", num_envs, 1)
    _check_int("seed", seed, 0)
    _check_int("record_video", record_video, 0)
    if record_video > episodes:
        raise ValueError(f"record_video: expected at most episodes={episodes}, got {record_video}")
    if not callable(policy):
        raise ValueError(f"policy: expected a TorchRL policy (callable), got {type(policy)}")
    name = task_name(task)
    cycle = _check_instructions(instructions, name, env_options or {})
    options = _env_options(env_options, max_steps, record_video, video_size, name)
    fields, hz = stage_fields(name), control_hz(options, name)
    device = _device(policy)
    width = min(num_envs, episodes)
    env = make_env(name, num_envs=width, serial=serial, **options)
    primer = _primer(policy)
    if primer is not None:
        env.append_transform(primer)
    training = policy.training if isinstance(policy, nn.Module) else None
    cuda = [device.index or 0] if device.type == "cuda" else []
    try:
        if isinstance(policy, nn.Module):
            policy.eval()
        if cuda:
            torch.cuda.reset_peak_memory_stats(device)
        with torch.random.fork_rng(devices=cuda), torch.no_grad(), set_recurrent_mode(False):
            torch.manual_seed(seed)
            if callable(getattr(policy, "seed", None)):
                policy.seed(seed)
            return _roll(
                policy, env, name, episodes, width, seed, record_video, fields, hz, device, cycle
            )
    finally:
        if training is not None:
            policy.train(training)
        env.close()


def _roll(
    policy, env: EnvBase, task, episodes, width, seed, record_video, fields, hz, device, cycle
) -> list[EpisodeResult]:
    batched = width > 1

    def row(td: TensorDictBase, i: int) -> TensorDictBase:
        return td[i] if batched else td

    def start(episode: int) -> _Running:
        return _Running(episode, seed + episode, episode < record_video)

    def reset_kwargs(run: _Running) -> dict[str, Any]:
        options: dict[str, Any] = {}
        if run.record and not is_maniskill(task):  # the render camera (recat_rl.envs.recording)
            options["record"] = True
        if cycle:
            options["instruction"] = cycle[run.episode % len(cycle)]
        return {"seed": run.seed, "options": options} if options else {"seed": run.seed}

    running: list[_Running | None] = [start(e) for e in range(width)]
    upcoming = iter(range(width, episodes))
    if batched:
        td = env.reset(list_of_kwargs=[reset_kwargs(r) for r in running])
    else:
        td = env.reset(**reset_kwargs(running[0]))
    for i, run in enumerate(running):
        run.instruction = str(row(td, i).get_non_tensor(keys.INSTRUCTION))
        run.observe(row(td, i), fields)
    if callable(getattr(policy, "bind_env", None)):
        policy.bind_env(env)
    results: list[EpisodeResult] = []
    while any(r is not None for r in running):
        active = torch.tensor([r is not None for r in running])
        sync = device.type == "cuda"
        if sync:
            torch.cuda.synchronize(device)
        feed = td if batched else td.unsqueeze(0)
        feed = feed.to(device) if device.type != "cpu" else feed
        tic = time.perf_counter()
        out = policy(feed)
        if sync:
            torch.cuda.synchronize(device)
        latency = time.perf_counter() - tic
        out = out.to("cpu") if device.type != "cpu" else out
        td = out if batched else out.squeeze(0)
        if batched:
            td.set("_step", active)
        td = env.step(td)
        nxt = td.get("next")
        resets: list[int] = []
        for i, run in enumerate(running):
            if run is None:
                continue
            last = row(nxt, i)
            run.latency_s.append(latency)
            run.observe(last, fields)
            if bool(last.get("done").item()):
                results.append(_finish(task, run, last, fields, hz, device))
                following = next(upcoming, None)
                running[i] = None if following is None else start(following)
                if following is not None:
                    resets.append(i)
        td = env.step_mdp(td)
        if not resets:
            continue
        if batched:
            td.set("_reset", torch.tensor([i in resets for i in range(width)]).unsqueeze(-1))
            seeds = [reset_kwargs(running[i]) if i in resets else {} for i in range(width)]
            td = env.reset(td, list_of_kwargs=seeds)
        else:
            td = env.reset(**reset_kwargs(running[0]))
        for i in resets:
            running[i].instruction = str(row(td, i).get_non_tensor(keys.INSTRUCTION))
            running[i].observe(row(td, i), fields)
    return sorted(results, key=lambda r: r.episode)
