"""Spatial recall (the paper's *sponge*): put the sponge on the plate, then back where it was.

The yellow sponge starts at a random, unmarked table position. It is picked, placed on the white
plate and released; then picked again and returned to its start. Once it has left, nothing in
the scene shows where the start was. The episode ends when the sponge, after having been on the
plate, is released on the table off the plate; success is a return within ``radius`` (default
3 cm; the paper uses 2-4 cm) of the start centre.

Instruction: ``"put the sponge on the plate, then put it back where it was"``. Default episode
limit: 20 s (300 steps at 15 Hz). The instruction may name the sponge as already gripped
instead, ``"put the sponge in the gripper on the plate, then put it back where it was"``
(:meth:`RecallEnv.make_instruction` with ``held=True``): the episode then starts with the
gripper closed on the sponge where it rests at its start, so the first pick is done (and the
arm starts there, not at a jittered home: ``layout_jitter`` moves only the plate). The memory
demand is the same (once the sponge has left, nothing in the scene shows where it was; at the
start, the arm's own pose does); what goes is the visual search for a small object at one of
several places in a 32-pixel view, which is the CPU studies' variant: a small policy trained
for minutes went to a place without the sponge and never picked it in most rollouts, so no
method got past the first stage and memory could not decide the outcome.

Stage fields (``info``): ``on_plate`` (the sponge was released on the plate), ``returned``
(released off the plate after that), ``return_error`` (m, distance from the start at the
return; -1 before), ``returned_right`` / ``returned_wrong`` (within / beyond ``radius``), and
``success``. Stage-table columns: :meth:`RecallEnv.stage_columns`; the expert:
:meth:`RecallEnv.expert_plan`.

Layout options for ``reset(options=...)``: ``start_xy``, ``plate_xy``.

Examples:
    >>> env = RecallEnv(render_images=False)
    >>> _, info = env.reset(seed=0, options={"start_xy": (0.4, 0.2)})
    >>> env.start_xy.tolist(), info["on_plate"]
    ([0.4, 0.2], False)
    >>> env.close()
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from recat_rl.envs._assets import add_cylinder
from recat_rl.envs.base import PandaTaskEnv
from recat_rl.envs.experts import CLOSED, HOVER, OPEN, Planner
from recat_rl.envs.instructions import starts_held
from recat_rl.envs.stages import StageColumn, Stages, field_column, success_column

SPONGE_HALF = (0.045, 0.025, 0.02)  # 9 x 5 x 4 cm: a few pixels more in 32 px views
PLATE_RADIUS, PLATE_HEIGHT = 0.07, 0.01


class RecallEnv(PandaTaskEnv):
    """Sponge to the plate and back to its unmarked start (see the module docstring)."""

    task: ClassVar[str] = "recall"
    cue_positions: ClassVar[tuple[str, ...]] = ("start_xy",)
    stage_fields: ClassVar[dict[str, type]] = {
        "on_plate": bool,
        "returned": bool,
        "return_error": float,
        "returned_right": bool,
        "returned_wrong": bool,
    }

    def __init__(self, *args: Any, radius: float = 0.03, **kwargs: Any) -> None:
        if not 0.0 < radius < 0.2:
            raise ValueError(f"radius: expected a success radius in (0, 0.2) m, got {radius!r}")
        self.radius = float(radius)
        super().__init__(*args, **kwargs)

    @classmethod
    def make_instruction(cls, held: bool = False) -> str:
        """The task's instruction; ``held``: the episode starts with the sponge gripped.

        Examples:
            >>> RecallEnv.make_instruction(held=True)
            'put the sponge in the gripper on the plate, then put it back where it was'
        """
        sponge = "the sponge in the gripper" if held else "the sponge"
        return f"put {sponge} on the plate, then put it back where it was"

    def parse_instruction(self, instruction: str) -> None:
        if not isinstance(instruction, str) or "sponge" not in instruction.lower():
            raise ValueError(
                f"instruction {instruction!r}: expected an instruction about the sponge, e.g. "
                f"{self.make_instruction()!r}"
            )
        self.start_held = starts_held(instruction)

    def step_limit(self) -> int:
        return self.steps(20.0)

    def build_scene(self, options: dict[str, Any]) -> None:
        spacing = {"start_xy": 0.0, "plate_xy": 0.2}
        given = {k: options.pop(k) for k in list(options) if k in spacing}
        xy = self.sample_layout(spacing, given)
        self.start_xy, self.plate_xy = xy["start_xy"], xy["plate_xy"]
        add_cylinder(
            self.client,
            PLATE_RADIUS,
            PLATE_HEIGHT,
            (*self.plate_xy, PLATE_HEIGHT / 2),
            (0.95, 0.95, 0.95, 1.0),
        )
        rest = (*self.start_xy, SPONGE_HALF[2])
        self.sponge = self.box(SPONGE_HALF, rest, (0.95, 0.85, 0.2, 1.0), mass=0.05)
        self.arm.make_graspable(self.sponge, grasp_width=0.06)
        if self.start_held:
            self.start_holding(self.sponge, rest)
        self.on_plate = False
        self.returned = False
        self.return_error = -1.0

    def update_stage(self) -> bool:
        if self.arm.held == self.sponge:
            return False
        sponge = self.position(self.sponge)
        over_plate = np.linalg.norm(sponge[:2] - self.plate_xy) < PLATE_RADIUS
        if not self.on_plate:
            self.on_plate = bool(over_plate and sponge[2] < PLATE_HEIGHT + SPONGE_HALF[2] + 0.01)
            return False
        if not over_plate and sponge[2] < SPONGE_HALF[2] + 0.01:
            self.returned = True
            self.return_error = float(np.linalg.norm(sponge[:2] - self.start_xy))
        return self.returned

    def stage(self) -> dict[str, Any]:
        right = self.returned and self.return_error <= self.radius
        return {
            "on_plate": self.on_plate,
            "returned": self.returned,
            "return_error": self.return_error,
            "returned_right": right,
            "returned_wrong": self.returned and not right,
        }

    @property
    def success(self) -> bool:
        return bool(self.returned and self.return_error <= self.radius)

    def expert_plan(self, plan: Planner) -> None:
        """Sponge to the plate (lifted from its start, or picked there first), release, pick it
        again, back to the start."""
        z = SPONGE_HALF[2]
        if self.start_held:
            plan.go(*self.start_xy, HOVER, CLOSED, 10)
        else:
            plan.pick(self.start_xy, z)
        plan.place(self.plate_xy, PLATE_HEIGHT + z + 0.004)
        # lifting it off the plate (higher than on the way in): the same view whatever the
        # start (grasping it where it rests, 4 mm below the release height, so that the view
        # differs from the one right after the release)
        plan.pick(self.plate_xy, PLATE_HEIGHT + z, lift_label="decision", lift=HOVER + 0.04)
        # arrive higher than the first lift off the start, so that the two views differ
        plan.place(self.start_xy, z + 0.004, approach=HOVER + 0.04)
        plan.go(*self.start_xy, HOVER, OPEN, 4)

    @classmethod
    def progress_caption(cls, stages: Stages) -> str:
        """Once returned, how far from its start the sponge was put back; else nothing."""
        if not stages.get("returned"):
            return ""
        return f"returned {100 * stages['return_error']:.1f} cm from its start"

    @classmethod
    def stage_columns(cls, episodes: Sequence[Stages]) -> list[StageColumn]:
        """The paper's *Sponge* columns (its names in brackets): ``on_plate`` ["Pick sponge,
        put on plate"], ``returned_wrong`` ["Returned to wrong position"], ``success``
        ["Returned to same position / Success"].

        Examples:
            >>> [c.key for c in RecallEnv.stage_columns([])]
            ['on_plate', 'returned_wrong', 'success']
        """
        return [
            field_column("on_plate", "sponge on plate"),
            field_column("returned_wrong", "returned to wrong position"),
            success_column("returned to same position (success)"),
        ]
