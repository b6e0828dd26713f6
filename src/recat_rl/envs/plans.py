"""The waypoint plans of each task's scripted expert (see :mod:`recat_rl.envs.experts`).

Examples:
    >>> sorted(PLANS)
    ['count', 'pick_place', 'recall', 'timer']
"""

from __future__ import annotations

from recat_rl.envs import count, pick_place, recall, timer
from recat_rl.envs.experts import CLOSED, HOVER, OPEN, PLANS, Planner, register_plan

__all__ = ["PLANS"]


@register_plan("count")
def count_plan(env: count.CountEnv, plan: Planner) -> None:
    """N scoop cycles (source -> pot, decision pose over the pot), scoop down, flower to pot
    (if the instruction has the flower)."""
    tip = count.TOOL_HALF[2]  # the scoop's centre sits at the grasp point
    # Every cycle leaves the source and the pot higher (HOVER + 0.04) than it arrives (HOVER):
    # the view after a dip or a dump then differs from the view before it, and the only repeated
    # view with different next moves is the decision pose over the pot (after scoop k or N).
    for _ in range(env.count_target):
        plan.new_cycle()
        plan.go(*env.source_xy, HOVER, CLOSED, 18)
        plan.go(*env.source_xy, count.SOURCE_TOP + 0.015 + tip, CLOSED, 10)
        plan.go(*env.source_xy, HOVER + 0.04, CLOSED, 10)
        plan.go(*env.pot_xy, HOVER, CLOSED, 18)
        plan.go(*env.pot_xy, count.POT_HEIGHT + 0.03 + tip, CLOSED, 8)
        plan.go(*env.pot_xy, HOVER + 0.04, CLOSED, 10, label="decision")
    plan.new_cycle()
    plan.place(env.pad_xy, 0.008 + tip + 0.008)
    if not env.plant_flower:
        return
    plan.pick(env.flower_xy, count.FLOWER_HALF[2])
    plan.place(env.pot_xy, count.POT_HEIGHT + count.FLOWER_HALF[2] + 0.01)
    plan.go(*env.pot_xy, HOVER, OPEN, 4)


@register_plan("timer")
def timer_plan(env: timer.TimerEnv, plan: Planner) -> None:
    """Pot to the stove, keep still for T (label ``"wait"``), pepper into the pot."""
    plan.pick(env.pot_xy, timer.POT_HEIGHT / 2)
    stove_z = timer.STOVE_TOP + timer.POT_HEIGHT / 2 + 0.004
    plan.go(*env.stove_xy, HOVER, CLOSED, 18)
    plan.go(*env.stove_xy, stove_z, CLOSED, 10)
    plan.go(*env.stove_xy, stove_z, OPEN, 3)
    # the wait starts at the release (end of opening) and ends ~3 steps into the next move
    plan.hold(env.steps(env.wait_target) - round(4 * plan.rate), label="wait")
    plan.pick(env.pepper_xy, timer.PEPPER_HALF[2])
    pot_top = timer.STOVE_TOP + timer.POT_HEIGHT
    plan.place(env.stove_xy, pot_top + timer.PEPPER_HALF[2] + 0.01)
    plan.go(*env.stove_xy, HOVER, OPEN, 4)


@register_plan("recall")
def recall_plan(env: recall.RecallEnv, plan: Planner) -> None:
    """Sponge to the plate, release, pick it again, back to the start."""
    z = recall.SPONGE_HALF[2]
    plan.pick(env.start_xy, z)
    plate_z = recall.PLATE_HEIGHT + z + 0.004
    plan.place(env.plate_xy, plate_z)
    # lifting it off the plate (higher than on the way in): the same view whatever the start
    # (grasping it where it rests, 4 mm below the release height, so that the view differs
    # from the one right after the release)
    rest_z = recall.PLATE_HEIGHT + z
    plan.pick(env.plate_xy, rest_z, lift_label="decision", lift=HOVER + 0.04)
    # arrive higher than the first lift off the start, so that the two views differ
    plan.place(env.start_xy, z + 0.004, approach=HOVER + 0.04)
    plan.go(*env.start_xy, HOVER, OPEN, 4)


@register_plan("pick_place")
def pick_place_plan(env: pick_place.PickPlaceEnv, plan: Planner) -> None:
    """Cube to the target."""
    plan.pick(env.cube_xy, pick_place.CUBE_HALF)
    plan.place(env.target_xy, pick_place.TARGET_TOP + pick_place.CUBE_HALF + 0.004)
    plan.go(*env.target_xy, HOVER, OPEN, 4)
