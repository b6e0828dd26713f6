"""Counting (the paper's *plant* task): exactly N scoops from a source bin to a pot.

The episode starts with a scoop (an orange stick) in the gripper. A scoop is counted when the
scoop's tip first dips into the brown source bin (tip below 6 cm over the bin) and then into the
green pot (tip below 11 cm over the pot's disc). Nothing in the scene changes when a scoop
is made, so the view after scoop 1 and scoop N is the same: only memory tells whether to scoop
again. After N scoops the scoop is put down on the grey rest pad and the pink flower is placed
into the pot (released at most 2 cm above its top, inside its rim). The episode terminates when the flower is planted;
success needs exactly N scoops and the scoop resting on the pad.

Instruction: ``"transfer two scoops of soil into the pot, then put the scoop down and plant the
flower"``; counts 1 to 5 ("one" ... "five" or digits) are supported. Default episode limit:
``200 + 160 * N`` steps at 15 Hz (about twice the expert's mean duration, 130 + 78 N steps).

Stage fields (``info``): ``scoops`` (completed scoops), ``tool_down`` (scoop released on the
pad), ``flower_planted``, ``count_target`` (N), and ``success``.

Layout options for ``reset(options=...)``: ``source_xy``, ``pot_xy``, ``pad_xy``, ``flower_xy``
(each a pair of floats; the rest is random).

Examples:
    >>> env = CountEnv(image_size=32, render_images=False)
    >>> obs, info = env.reset(seed=0)
    >>> info["scoops"], info["count_target"], info["success"]
    (0, 2, False)
    >>> env.close()
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import pybullet as p

from recat_rl.envs._assets import add_cylinder
from recat_rl.envs.base import PandaTaskEnv
from recat_rl.envs.instructions import number_word, parse_number
from recat_rl.envs.robot import HOME

SUPPORTED_COUNTS = range(1, 6)
XY_LOW, XY_HIGH = (0.35, -0.35), (0.65, 0.35)
SOURCE_HALF = 0.06
SOURCE_TOP = 0.03
POT_RADIUS, POT_HEIGHT = 0.05, 0.06
PAD_HALF = 0.05
TOOL_HALF = (0.02, 0.02, 0.04)
FLOWER_HALF = (0.015, 0.015, 0.03)
FILL_DEPTH = 0.06  # tip height over the table that counts as inside the source bin
DUMP_DEPTH = 0.11  # tip height over the table that counts as inside the pot


class CountEnv(PandaTaskEnv):
    """Scoop exactly N times, put the scoop down, plant the flower (see the module docstring)."""

    task: ClassVar[str] = "count"
    stage_fields: ClassVar[dict[str, type]] = {
        "scoops": int,
        "tool_down": bool,
        "flower_planted": bool,
        "count_target": int,
    }

    def make_instruction(self, count: int = 2) -> str:
        scoops = "scoop" if count == 1 else "scoops"
        return (
            f"transfer {number_word(count)} {scoops} of soil into the pot, "
            "then put the scoop down and plant the flower"
        )

    def parse_instruction(self, instruction: str) -> None:
        self.count_target = parse_number(instruction, "scoop", SUPPORTED_COUNTS)

    def step_limit(self) -> int:
        return 200 + 160 * self.count_target

    def build_scene(self, options: dict[str, Any]) -> None:
        spacing = {"source_xy": 0.0, "pot_xy": 0.17, "pad_xy": 0.15, "flower_xy": 0.12}
        given = {k: options.pop(k) for k in list(options) if k in spacing}
        xy = self.sample_layout(spacing, given, XY_LOW, XY_HIGH)
        self.source_xy, self.pot_xy = xy["source_xy"], xy["pot_xy"]
        self.pad_xy, self.flower_xy = xy["pad_xy"], xy["flower_xy"]
        self.box(
            (SOURCE_HALF, SOURCE_HALF, SOURCE_TOP / 2),
            (*self.source_xy, SOURCE_TOP / 2),
            (0.35, 0.2, 0.1, 1.0),
        )
        add_cylinder(
            self.client,
            POT_RADIUS,
            POT_HEIGHT,
            (*self.pot_xy, POT_HEIGHT / 2),
            (0.1, 0.55, 0.2, 1.0),
        )
        self.box((PAD_HALF, PAD_HALF, 0.004), (*self.pad_xy, 0.004), (0.5, 0.5, 0.5, 1.0))
        self.flower = self.box(
            FLOWER_HALF, (*self.flower_xy, FLOWER_HALF[2]), (0.95, 0.4, 0.7, 1.0), mass=0.05
        )
        self.arm.reset(HOME, 0.02)
        self.tool = self.box(
            TOOL_HALF, tuple(self.arm.grasp_point()), (0.95, 0.55, 0.1, 1.0), mass=0.1
        )
        self.arm.make_graspable(self.tool, grasp_width=0.04)
        self.arm.make_graspable(self.flower, grasp_width=0.04)
        self.arm.attach(self.tool)
        self.scoops = 0
        self.filled = False
        self.tool_down = False
        self.flower_planted = False

    def tool_tip(self) -> np.ndarray:
        pos, orn = p.getBasePositionAndOrientation(self.tool, physicsClientId=self.client)
        rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return np.asarray(pos) + rot @ np.array([0.0, 0.0, -TOOL_HALF[2]])

    def update_stage(self) -> bool:
        held = self.arm.held
        if held == self.tool:
            tip = self.tool_tip()
            if np.abs(tip[:2] - self.source_xy).max() < SOURCE_HALF and tip[2] < FILL_DEPTH:
                self.filled = True
            elif (
                self.filled
                and np.linalg.norm(tip[:2] - self.pot_xy) < POT_RADIUS + 0.01
                and tip[2] < DUMP_DEPTH
            ):
                self.scoops += 1
                self.filled = False
        tool = self.position(self.tool)
        self.tool_down = (
            held != self.tool
            and np.abs(tool[:2] - self.pad_xy).max() < PAD_HALF + 0.02
            and tool[2] < 0.1
        )
        flower = self.position(self.flower)
        self.flower_planted = bool(
            held != self.flower
            and np.linalg.norm(flower[:2] - self.pot_xy) < POT_RADIUS
            and POT_HEIGHT < flower[2] < POT_HEIGHT + FLOWER_HALF[2] + 0.02
        )
        return self.flower_planted

    def stage(self) -> dict[str, Any]:
        return {
            "scoops": self.scoops,
            "tool_down": self.tool_down,
            "flower_planted": self.flower_planted,
            "count_target": self.count_target,
        }

    @property
    def success(self) -> bool:
        return bool(self.flower_planted and self.tool_down and self.scoops == self.count_target)
