"""The waypoint plans of each task's scripted expert (see :mod:`recat_rl.envs.experts`).

Examples:
    >>> sorted(PLANS)[:1]
    ['count']
"""

from __future__ import annotations

from recat_rl.envs import count
from recat_rl.envs.experts import CLOSED, HOVER, OPEN, PLANS, Planner, register_plan

__all__ = ["PLANS"]


@register_plan("count")
def count_plan(env: count.CountEnv, plan: Planner) -> None:
    """N scoop cycles (source -> pot, decision pose over the pot), scoop down, flower to pot."""
    tip = count.TOOL_HALF[2]  # the scoop's centre sits at the grasp point
    for _ in range(env.count_target):
        plan.new_cycle()
        plan.go(*env.source_xy, HOVER, CLOSED, 18)
        plan.go(*env.source_xy, count.SOURCE_TOP + 0.015 + tip, CLOSED, 10)
        plan.go(*env.source_xy, HOVER, CLOSED, 10)
        plan.go(*env.pot_xy, HOVER, CLOSED, 18)
        plan.go(*env.pot_xy, count.POT_HEIGHT + 0.03 + tip, CLOSED, 8)
        # the decision pose (above the pre-dump pose): the same after every scoop
        plan.go(*env.pot_xy, HOVER + 0.04, CLOSED, 10, label="decision")
    plan.new_cycle()
    plan.place(env.pad_xy, 0.008 + tip + 0.008)
    plan.pick(env.flower_xy, count.FLOWER_HALF[2])
    plan.place(env.pot_xy, count.POT_HEIGHT + count.FLOWER_HALF[2] + 0.01)
    plan.go(*env.pot_xy, HOVER, OPEN, 4)
