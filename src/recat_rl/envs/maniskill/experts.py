"""Scripted experts of ReCAT's ManiSkill tasks, from privileged state (no motion planning).

An expert reads the task's layout (zone centres, the cube's start) and parameter (N, T) right
after ``reset`` and plans a list of :class:`Target` s: a TCP position, a gripper command and a
number of steps to hold once reached. At every step it emits the ``pd_ee_delta_pos`` action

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

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from recat_rl.envs.maniskill.tasks import CUBE_HALF, TOUCH_Z, CountTask, RecallTask, TimerTask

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


def _xy(task, name: str) -> tuple[float, float]:
    x, y = task.xy(name)[0].tolist()
    return x, y


def _touch(plan: list[Target], xy, grip: float, hold: int = 0) -> None:
    plan.append(Target((*xy, HOVER), grip, tol=0.02))
    plan.append(Target((*xy, TOUCH_Z - 0.02), grip, hold))
    plan.append(Target((*xy, HOVER), grip, tol=0.02))


def _count(task: CountTask, rng: np.random.Generator) -> list[Target]:
    plan: list[Target] = []
    for _ in range(task.count_target):
        _touch(plan, _xy(task, "source"), CLOSED, _jitter(rng, 2))
        _touch(plan, _xy(task, "pot"), CLOSED, _jitter(rng, 2))
    _touch(plan, _xy(task, "rest"), CLOSED)
    return plan


def _timer(task: TimerTask, rng: np.random.Generator) -> list[Target]:
    plan: list[Target] = []
    stove = _xy(task, "stove")
    plan.append(Target((*stove, HOVER), CLOSED, _jitter(rng, 2), tol=0.02))
    # the wait starts at the first touch and runs while the TCP stays put
    plan.append(
        Target((*stove, TOUCH_Z - 0.02), CLOSED, round(task.wait_target * task.control_freq))
    )
    plan.append(Target((*stove, HOVER), CLOSED, tol=0.02))
    _touch(plan, _xy(task, "pepper"), CLOSED)
    return plan


def _recall(task: RecallTask, rng: np.random.Generator) -> list[Target]:
    plan: list[Target] = []
    grasp_z = CUBE_HALF - 0.005

    def carry(src, dst) -> None:
        plan.append(Target((*src, HOVER), OPEN, tol=0.02))
        plan.append(Target((*src, grasp_z), OPEN, _jitter(rng, 2), tol=0.005))
        plan.append(Target((*src, grasp_z), CLOSED, 6, tol=0.02))
        plan.append(Target((*src, HOVER), CLOSED, tol=0.02))
        plan.append(Target((*dst, HOVER), CLOSED, _jitter(rng, 2), tol=0.01))
        plan.append(Target((*dst, grasp_z + 0.01), CLOSED, tol=0.005))
        plan.append(Target((*dst, grasp_z + 0.01), OPEN, 6, tol=0.02))
        plan.append(Target((*dst, HOVER), OPEN, tol=0.02))

    start, plate = _xy(task, "start"), _xy(task, "plate")
    carry(start, plate)
    carry(plate, start)
    return plan


def _jitter(rng: np.random.Generator, steps: int) -> int:
    return round(steps * float(np.clip(rng.normal(1.0, 0.15), 0.7, 1.4)))


PLANS: dict[type, Callable[[object, np.random.Generator], list[Target]]] = {
    CountTask: _count,
    TimerTask: _timer,
    RecallTask: _recall,
}


def make_expert(env, seed: int | None = None) -> ManiSkillExpert:
    """The scripted expert of ``env`` (a :class:`~recat_rl.envs.maniskill.env.ManiSkillEnv`
    or a ManiSkill task), right after ``reset``."""
    task = env.unwrapped
    plan = PLANS.get(type(task))
    if plan is None:
        known = sorted(c.__name__ for c in PLANS)
        raise ValueError(f"env: no expert for {type(task).__name__}; known: {known}")
    return ManiSkillExpert(task, plan(task, np.random.default_rng(seed)))
