"""Pick-and-place (Markovian control): put the blue cube on the visible green target.

Everything the policy needs is in the current observation, so a memoryless policy can solve
it. The episode ends when the cube is released resting on the target (success).

Instruction: ``"put the blue cube on the green target"``. Default episode limit: 150 steps.

Stage fields (``info``): ``grasped`` (the cube has been held), ``placed``, and ``success``;
stage-table columns: :meth:`PickPlaceEnv.stage_columns`; the expert:
:meth:`PickPlaceEnv.expert_plan`.
Layout options for ``reset(options=...)``: ``cube_xy``, ``target_xy``.

Examples:
    >>> env = PickPlaceEnv(render_images=False)
    >>> _, info = env.reset(seed=0)
    >>> info
    {'grasped': False, 'placed': False, 'success': False}
    >>> env.close()
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from recat_rl.envs.base import PandaTaskEnv
from recat_rl.envs.experts import HOVER, OPEN, Planner
from recat_rl.envs.stages import StageColumn, Stages, field_column, success_column

CUBE_HALF = 0.02
TARGET_HALF, TARGET_TOP = 0.05, 0.008


class PickPlaceEnv(PandaTaskEnv):
    """Cube onto the target (see the module docstring)."""

    task: ClassVar[str] = "pick_place"
    stage_fields: ClassVar[dict[str, type]] = {"grasped": bool, "placed": bool}

    def make_instruction(self) -> str:
        return "put the blue cube on the green target"

    def parse_instruction(self, instruction: str) -> None:
        if not isinstance(instruction, str) or "cube" not in instruction.lower():
            raise ValueError(
                f"instruction {instruction!r}: expected an instruction about the cube, e.g. "
                f"{self.make_instruction()!r}"
            )

    def step_limit(self) -> int:
        return 150

    def build_scene(self, options: dict[str, Any]) -> None:
        spacing = {"cube_xy": 0.0, "target_xy": 0.15}
        given = {k: options.pop(k) for k in list(options) if k in spacing}
        xy = self.sample_layout(spacing, given)
        self.cube_xy, self.target_xy = xy["cube_xy"], xy["target_xy"]
        self.box(
            (TARGET_HALF, TARGET_HALF, TARGET_TOP / 2),
            (*self.target_xy, TARGET_TOP / 2),
            (0.2, 0.7, 0.3, 1.0),
        )
        self.cube = self.box(
            (CUBE_HALF,) * 3, (*self.cube_xy, CUBE_HALF), (0.2, 0.3, 0.9, 1.0), mass=0.05
        )
        self.arm.make_graspable(self.cube, grasp_width=0.05)
        self.grasped = False
        self.placed = False

    def update_stage(self) -> bool:
        if self.arm.held == self.cube:
            self.grasped = True
            return False
        cube = self.position(self.cube)
        self.placed = bool(
            self.grasped
            and np.abs(cube[:2] - self.target_xy).max() < TARGET_HALF
            and cube[2] < TARGET_TOP + CUBE_HALF + 0.01
        )
        return self.placed

    def stage(self) -> dict[str, Any]:
        return {"grasped": self.grasped, "placed": self.placed}

    @property
    def success(self) -> bool:
        return self.placed

    def expert_plan(self, plan: Planner) -> None:
        """Cube to the target."""
        plan.pick(self.cube_xy, CUBE_HALF)
        plan.place(self.target_xy, TARGET_TOP + CUBE_HALF + 0.004)
        plan.go(*self.target_xy, HOVER, OPEN, 4)

    @classmethod
    def stage_columns(cls, episodes: Sequence[Stages]) -> list[StageColumn]:
        """``grasped``, ``success`` (placed on the target).

        Examples:
            >>> [c.label for c in PickPlaceEnv.stage_columns([])]
            ['cube grasped', 'placed (success)']
        """
        return [field_column("grasped", "cube grasped"), success_column("placed (success)")]
