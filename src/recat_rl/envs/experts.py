"""Scripted experts with privileged state: joint-space waypoint plans solved by IK.

Each task plans its own expert (:meth:`~recat_rl.envs.base.PandaTaskEnv.expert_plan`, with the
:class:`Planner` of this module); :func:`make_expert` runs it. An expert reads the task's
privileged layout (object positions, the instruction's count or duration) right after
``reset`` and plans a list of :class:`Waypoint` s: a grasp-point position
(the gripper pointing down), a gripper width and a duration in control steps. Each waypoint is
turned into joint targets by :meth:`~recat_rl.envs.robot.Panda.solve_ik` (deterministic: every
solve starts from the home posture, so the same position always gives the same joints), and the
expert emits, at every step, the smoothstep interpolation

    a_t = q_prev + s(k / n) * (q_next - q_prev),   s(u) = 3u^2 - 2u^3,

between the previous and the next waypoint (joints and width), holding the last one at the end.
Durations vary from episode to episode (and from one repetition of a motion to the next, like
the paper's scoop durations): every segment is scaled by a factor drawn from
``clip(N(1, 0.15), 0.7, 1.4)`` and every repeated cycle by a second factor
``clip(N(1, 0.15), 0.7, 1.4)`` (``timing_noise=0``: every factor 1, the same durations in every
episode and cycle). Plans give their durations in steps at :data:`PLAN_HZ`; at
another control rate they are rescaled (``round(steps * control_hz / PLAN_HZ)``, at least 1), so
the motions take the same time in fewer, longer actions.

Examples:
    >>> from recat_rl.envs.count import CountEnv
    >>> env = CountEnv(render_images=False)
    >>> _ = env.reset(seed=0)
    >>> expert = make_expert(env, seed=0)
    >>> expert.act().shape
    (8,)
    >>> env.close()
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recat_rl.envs.base import PandaTaskEnv
from recat_rl.envs.robot import MAX_WIDTH

HOVER = 0.25  # grasp-point height for moves between objects
OPEN, CLOSED = MAX_WIDTH, 0.0
PLAN_HZ = 15.0  # the control rate of the plans' step counts


@dataclass(frozen=True)
class Waypoint:
    """Reach grasp-point ``xyz`` with gripper ``width`` in ``steps`` control steps.

    ``label`` names the phase (e.g. ``"decision"`` for the pose where the correct next motion
    depends on memory); :attr:`ScriptedExpert.label` reports it while the segment runs.
    """

    xyz: tuple[float, float, float]
    width: float
    steps: int
    label: str = ""


class Planner:
    """Builds waypoint lists with randomized durations (``steps`` at :data:`PLAN_HZ`, scaled by
    ``rate = control_hz / PLAN_HZ``, and by factors of standard deviation ``timing_noise``)."""

    def __init__(
        self, rng: np.random.Generator, rate: float = 1.0, timing_noise: float = 0.15
    ) -> None:
        if not rate > 0:
            raise ValueError(f"rate: expected control_hz / PLAN_HZ > 0, got {rate!r}")
        if not 0 <= timing_noise < 1:
            raise ValueError(
                f"timing_noise: expected a standard deviation in [0, 1), got {timing_noise!r}"
            )
        self.rng = rng
        self.rate = float(rate)
        self.timing_noise = float(timing_noise)
        self.cycle = 1.0
        self.points: list[Waypoint] = []

    def factor(self) -> float:
        return float(np.clip(self.rng.normal(1.0, self.timing_noise), 0.7, 1.4))

    def new_cycle(self) -> None:
        """Draw the speed factor shared by the next repeated motion."""
        self.cycle = self.factor()

    def go(self, x: float, y: float, z: float, width: float, steps: float, label: str = "") -> None:
        """Reach ``(x, y, z)`` with ``width`` in about ``steps`` steps (randomly scaled).

        A waypoint equal to the last one is skipped: standing still is only ever explicit
        (:meth:`hold`), so that the expert never idles where a memoryless policy would stall.
        """
        n = max(1, round(steps * self.rate * self.factor() * self.cycle))
        point = Waypoint((float(x), float(y), float(z)), float(width), n, label)
        last = self.points[-1] if self.points else None
        if last is not None and (last.xyz, last.width) == (point.xyz, point.width):
            return
        self.points.append(point)

    def hold(self, steps: int, label: str = "", width: float | None = None) -> None:
        """Stay exactly at the last waypoint's position for ``steps`` steps (no randomization),
        with its gripper width or, given ``width``, moving the fingers to it."""
        last = self.points[-1]
        width = last.width if width is None else float(width)
        self.points.append(Waypoint(last.xyz, width, int(steps), label))

    def pick(self, xy, z: float, lift_label: str = "", lift: float = HOVER) -> None:
        """Hover over ``xy``, descend to ``z``, close, lift to ``lift`` (label ``lift_label``)."""
        self.go(*xy, HOVER, OPEN, 18)
        self.go(*xy, z, OPEN, 10)
        self.go(*xy, z, CLOSED, 5)
        self.go(*xy, lift, CLOSED, 10, label=lift_label)

    def place(self, xy, z: float, approach: float = HOVER) -> None:
        """Carry to ``approach`` height over ``xy``, descend to ``z``, open, lift."""
        self.go(*xy, approach, CLOSED, 18)
        self.go(*xy, z, CLOSED, 10)
        self.go(*xy, z, OPEN, 5)
        self.go(*xy, HOVER, OPEN, 8)


class ScriptedExpert:
    """Follows a waypoint plan on one task env (see the module docstring)."""

    def __init__(self, env: PandaTaskEnv, plan: list[Waypoint]) -> None:
        self.env = env
        arm = env.arm
        cache: dict[tuple[float, float, float], np.ndarray] = {}
        self.targets: list[np.ndarray] = []
        self.steps: list[int] = []
        for w in plan:
            if w.xyz not in cache:
                cache[w.xyz] = arm.solve_ik(np.array(w.xyz))
            self.targets.append(np.append(cache[w.xyz], w.width))
            self.steps.append(w.steps)
        self.labels = [w.label for w in plan]
        self.label = ""
        self.start = arm.commanded.astype(np.float64).copy()
        self.segment = 0
        self.k = 0

    @property
    def done(self) -> bool:
        """Whether the plan has been executed to its end."""
        return self.segment >= len(self.targets)

    def act(self) -> np.ndarray:
        """The next action (float32 ``[8]``)."""
        if self.done:
            self.label = "end"
            return self.targets[-1].astype(np.float32)
        self.label = self.labels[self.segment]
        prev = self.start if self.segment == 0 else self.targets[self.segment - 1]
        nxt, n = self.targets[self.segment], self.steps[self.segment]
        self.k += 1
        u = self.k / n
        s = 3 * u**2 - 2 * u**3
        action = prev + s * (nxt - prev)
        if self.k >= n:
            self.segment += 1
            self.k = 0
        return action.astype(np.float32)


def make_expert(env, seed: int | None = None, timing_noise: float = 0.15) -> ScriptedExpert:
    """The scripted expert for ``env`` (a task env or a wrapper of one), right after ``reset``:
    the waypoints of its task's :meth:`~recat_rl.envs.base.PandaTaskEnv.expert_plan`, with
    durations drawn from ``seed`` (:class:`Planner`'s ``timing_noise``)."""
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, PandaTaskEnv):
        raise ValueError(
            f"env: expected a Panda task env (PandaTaskEnv), got {type(base).__name__}"
        )
    rate = base.control_hz / PLAN_HZ
    planner = Planner(np.random.default_rng(seed), rate=rate, timing_noise=timing_noise)
    base.expert_plan(planner)
    return ScriptedExpert(base, planner.points)
