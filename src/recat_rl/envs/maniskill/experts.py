"""Scripted experts of ReCAT's ManiSkill tasks, from privileged state (no motion planning).

Each task plans its own expert (``expert_plan(rng)`` of the classes in
:mod:`recat_rl.envs.maniskill.tasks`, with the helpers of this module): it reads the task's
layout (zone centres, the cube's start) and parameter (N, T) right after ``reset`` and returns
a list of :class:`Target` s: a TCP position, a gripper command and a number of steps to hold
once reached. At every step it emits the ``pd_ee_delta_pos`` action

    a_t = (clip(gain * (p* - p_t), -1, 1), g*),

with ``p_t`` the TCP position and ``p*`` the current target, which counts as reached when
``|p* - p_t| < tol`` (then it is held for its ``hold`` steps). Holds vary from episode to
episode (a factor ``clip(N(1, 0.15), 0.7, 1.4)``, seeded), except the timer's wait, which is
exactly ``T * control_hz`` steps. Experts drive one scene (``num_envs == 1``).

Examples:
    >>> from recat_rl.envs.maniskill.env import ManiSkillEnv
    >>> env = ManiSkillEnv("RecatCount-v1")
    >>> _ = env.reset(seed=0)
    >>> make_expert(env, seed=0).act().shape
    (4,)
    >>> env.close()
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HOVER = 0.15  # TCP height for moves between zones
OPEN, CLOSED = 1.0, -1.0
GAIN = 15.0


@dataclass(frozen=True)
class Target:
    """Reach TCP position ``xyz`` with gripper command ``grip``; then hold it ``hold`` steps."""

    xyz: tuple[float, float, float]
    grip: float
    hold: int = 0
    tol: float = 0.01


class ManiSkillExpert:
    """Follows a list of :class:`Target` on one ManiSkill task scene (module docstring)."""

    def __init__(self, task, plan: list[Target]) -> None:
        if task.num_envs != 1:
            raise ValueError(f"env: an expert drives one scene, got num_envs={task.num_envs}")
        self.task, self.plan = task, plan
        self.index, self.held = 0, 0

    @property
    def done(self) -> bool:
        """Whether the plan has been executed to its end."""
        return self.index >= len(self.plan)

    def act(self) -> np.ndarray:
        """The next action (float32 ``[4]``)."""
        target = self.plan[min(self.index, len(self.plan) - 1)]
        tcp = self.task.agent.tcp.pose.p[0].cpu().numpy()
        delta = np.asarray(target.xyz) - tcp
        if not self.done and np.linalg.norm(delta) < target.tol:
            self.held += 1
            if self.held > target.hold:
                self.index, self.held = self.index + 1, 0
        move = np.clip(GAIN * delta, -1.0, 1.0)
        return np.append(move, target.grip).astype(np.float32)


def touch(plan: list[Target], xy, grip: float, z: float, hold: int = 0) -> None:
    """Append the targets that touch ``xy`` from above: hover, down to height ``z`` (held
    ``hold`` steps), hover."""
    plan.append(Target((*xy, HOVER), grip, tol=0.02))
    plan.append(Target((*xy, z), grip, hold))
    plan.append(Target((*xy, HOVER), grip, tol=0.02))


def jitter(rng: np.random.Generator, steps: int) -> int:
    """``steps`` scaled by a factor ``clip(N(1, 0.15), 0.7, 1.4)`` drawn from ``rng``."""
    return round(steps * float(np.clip(rng.normal(1.0, 0.15), 0.7, 1.4)))


def make_expert(env, seed: int | None = None) -> ManiSkillExpert:
    """The scripted expert of ``env`` (a :class:`~recat_rl.envs.maniskill.env.ManiSkillEnv`
    or a ManiSkill task), right after ``reset``."""
    task = env.unwrapped
    if not callable(getattr(task, "expert_plan", None)):
        raise ValueError(
            f"env: no expert for {type(task).__name__}; ReCAT's ManiSkill tasks (RecatCount-v1, "
            "RecatTimer-v1, RecatRecall-v1) have one"
        )
    return ManiSkillExpert(task, task.expert_plan(np.random.default_rng(seed)))
