"""Counting (the paper's *plant* task): exactly N scoops from a source bin to a pot.

The episode starts with a scoop (an orange stick) in the gripper. A scoop is counted when the
scoop's tip first dips into the brown source bin and then into the green pot: a dip is the tip
at least halfway down from the expert's hover to its lowest point (tip below
:data:`FILL_DEPTH` = 12 cm over the table within 8 cm of the bin's centre, then below
:data:`DUMP_DEPTH` = 15 cm within 8 cm of the pot's axis; the expert goes to 4.5 cm and 9 cm
and hovers at 21 cm), so that a policy that makes the motion is counted and only the count
decides success. Nothing in the scene changes when a scoop is made, so the view after scoop 1
and scoop N is the same: only memory tells whether to scoop again. After N scoops the scoop is
put down on the grey rest pad; if the instruction says so ("... and plant the flower", the
default, the paper's task) the pink flower is then placed into the pot (released at most 2 cm
above its top, inside its rim). Without the flower (e.g. ``"transfer two scoops of soil into
the pot, then put the scoop down"``: a shorter episode, the same memory demand) there is no
flower in the scene. The episode terminates when the last stage is done (flower planted, or the
scoop put down) or at a scoop beyond N (an irrecoverable mistake); success needs exactly N
scoops, the scoop resting on the pad and, if instructed, the flower planted.

Instruction: ``"transfer two scoops of soil into the pot, then put the scoop down and plant the
flower"``; counts 1 to 5 ("one" ... "five" or digits) are supported. Default episode limit:
``(200 + 160 * N) / 15`` s with the flower, ``(100 + 160 * N) / 15`` s without (about twice the
expert's mean duration), i.e. ``200 + 160 * N`` steps at 15 Hz.

Stage fields (``info``): ``scoops`` (completed scoops), ``tool_down`` (scoop released on the
pad), ``flower_planted`` (always False without the flower), ``count_target`` (N),
``plant_flower`` (whether the instruction has the flower stage), and ``success``. Stage-table
columns: :meth:`CountEnv.stage_columns`; the expert: :meth:`CountEnv.expert_plan`.

Layout options for ``reset(options=...)``: ``source_xy``, ``pot_xy``, ``pad_xy``, ``flower_xy``
(each a pair of floats; the rest is random; ``flower_xy`` only with the flower).

Examples:
    >>> env = CountEnv(image_size=32, render_images=False)
    >>> obs, info = env.reset(seed=0)
    >>> info["scoops"], info["count_target"], info["success"], env.max_steps
    (0, 2, False, 520)
    >>> env = CountEnv(SHORT_INSTRUCTION, image_size=32, render_images=False, control_hz=5)
    >>> _ = env.reset(seed=0)
    >>> env.plant_flower, env.max_steps
    (False, 140)
    >>> env.close()
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import pybullet as p

from recat_rl.envs._assets import add_cylinder
from recat_rl.envs.base import PandaTaskEnv
from recat_rl.envs.experts import CLOSED, HOVER, OPEN, Planner
from recat_rl.envs.instructions import number_word, parse_number
from recat_rl.envs.stages import StageColumn, Stages, field_column, success_column, uniform

SUPPORTED_COUNTS = range(1, 6)
XY_LOW, XY_HIGH = (0.35, -0.35), (0.65, 0.35)
SOURCE_HALF = 0.06
SOURCE_TOP = 0.03
POT_RADIUS, POT_HEIGHT = 0.05, 0.06
PAD_HALF = 0.05
TOOL_HALF = (0.02, 0.02, 0.04)
FLOWER_HALF = (0.015, 0.015, 0.03)
FILL_DEPTH = 0.12  # tip height over the table that counts as a dip into the source bin
FILL_MARGIN = 0.02  # beyond the bin's half width (xy, max-norm), for the dip
DUMP_DEPTH = 0.15  # tip height over the table that counts as a dip into the pot
DUMP_MARGIN = 0.03  # beyond the pot's radius, for the dip
PAD_MARGIN = 0.03  # beyond the pad's half width, for the scoop put down
SHORT_INSTRUCTION = "transfer two scoops of soil into the pot, then put the scoop down"
"""the two-scoop task without the flower (the CPU demo's)"""


class CountEnv(PandaTaskEnv):
    """Scoop exactly N times, put the scoop down, plant the flower (see the module docstring)."""

    task: ClassVar[str] = "count"
    stage_fields: ClassVar[dict[str, type]] = {
        "scoops": int,
        "tool_down": bool,
        "flower_planted": bool,
        "count_target": int,
        "plant_flower": bool,
    }

    @classmethod
    def make_instruction(cls, count: int = 2, flower: bool = True) -> str:
        scoops = "scoop" if count == 1 else "scoops"
        return f"transfer {number_word(count)} {scoops} of soil into the pot, " + (
            "then put the scoop down and plant the flower" if flower else "then put the scoop down"
        )

    def parse_instruction(self, instruction: str) -> None:
        self.count_target = parse_number(instruction, "scoop", SUPPORTED_COUNTS)
        self.plant_flower = "flower" in instruction.lower()

    def step_limit(self) -> int:
        return self.steps(((200 if self.plant_flower else 100) + 160 * self.count_target) / 15)

    def build_scene(self, options: dict[str, Any]) -> None:
        spacing = {"source_xy": 0.0, "pot_xy": 0.17, "pad_xy": 0.15}
        if self.plant_flower:
            spacing["flower_xy"] = 0.12
        given = {k: options.pop(k) for k in list(options) if k in spacing}
        xy = self.sample_layout(spacing, given, XY_LOW, XY_HIGH)
        self.source_xy, self.pot_xy = xy["source_xy"], xy["pot_xy"]
        self.pad_xy, self.flower_xy = xy["pad_xy"], xy.get("flower_xy")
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
        self.flower = None
        if self.plant_flower:
            self.flower = self.box(
                FLOWER_HALF, (*self.flower_xy, FLOWER_HALF[2]), (0.95, 0.4, 0.7, 1.0), mass=0.05
            )
            self.arm.make_graspable(self.flower, grasp_width=0.04)
        self.arm.reset(self.home, 0.02)
        self.tool = self.box(
            TOOL_HALF, tuple(self.arm.grasp_point()), (0.95, 0.55, 0.1, 1.0), mass=0.1
        )
        self.arm.make_graspable(self.tool, grasp_width=0.04)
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
            if (
                np.abs(tip[:2] - self.source_xy).max() < SOURCE_HALF + FILL_MARGIN
                and tip[2] < FILL_DEPTH
            ):
                self.filled = True
            elif (
                self.filled
                and np.linalg.norm(tip[:2] - self.pot_xy) < POT_RADIUS + DUMP_MARGIN
                and tip[2] < DUMP_DEPTH
            ):
                self.scoops += 1
                self.filled = False
        tool = self.position(self.tool)
        self.tool_down = bool(
            held != self.tool
            and np.abs(tool[:2] - self.pad_xy).max() < PAD_HALF + PAD_MARGIN
            and tool[2] < 0.1
        )
        if self.flower is not None:
            flower = self.position(self.flower)
            self.flower_planted = bool(
                held != self.flower
                and np.linalg.norm(flower[:2] - self.pot_xy) < POT_RADIUS
                and POT_HEIGHT < flower[2] < POT_HEIGHT + FLOWER_HALF[2] + 0.02
            )
        done = self.flower_planted if self.plant_flower else self.tool_down
        return done or self.scoops > self.count_target

    def stage(self) -> dict[str, Any]:
        return {
            "scoops": self.scoops,
            "tool_down": self.tool_down,
            "flower_planted": self.flower_planted,
            "count_target": self.count_target,
            "plant_flower": self.plant_flower,
        }

    @property
    def success(self) -> bool:
        planted = self.flower_planted or not self.plant_flower
        return bool(planted and self.tool_down and self.scoops == self.count_target)

    def expert_plan(self, plan: Planner) -> None:
        """N scoop cycles (source -> pot, decision pose over the pot), scoop down, flower to pot
        (if the instruction has the flower)."""
        tip = TOOL_HALF[2]  # the scoop's centre sits at the grasp point
        # Every cycle leaves the source and the pot higher (HOVER + 0.04) than it arrives
        # (HOVER): the view after a dip or a dump then differs from the view before it, and the
        # only repeated view with different next moves is the decision pose over the pot (after
        # scoop k or N).
        for _ in range(self.count_target):
            plan.new_cycle()
            plan.go(*self.source_xy, HOVER, CLOSED, 18)
            plan.go(*self.source_xy, SOURCE_TOP + 0.015 + tip, CLOSED, 10)
            plan.go(*self.source_xy, HOVER + 0.04, CLOSED, 10)
            plan.go(*self.pot_xy, HOVER, CLOSED, 18)
            plan.go(*self.pot_xy, POT_HEIGHT + 0.03 + tip, CLOSED, 8)
            plan.go(*self.pot_xy, HOVER + 0.04, CLOSED, 10, label="decision")
        plan.new_cycle()
        plan.place(self.pad_xy, 0.008 + tip + 0.008)
        if not self.plant_flower:
            return
        plan.pick(self.flower_xy, FLOWER_HALF[2])
        plan.place(self.pot_xy, POT_HEIGHT + FLOWER_HALF[2] + 0.01)
        plan.go(*self.pot_xy, HOVER, OPEN, 4)

    @classmethod
    def progress_caption(cls, stages: Stages) -> str:
        """``"scoops: <made> of <instructed>"``."""
        return f"scoops: {stages['scoops']} of {stages['count_target']}"

    @classmethod
    def stage_columns(cls, episodes: Sequence[Stages]) -> list[StageColumn]:
        """The paper's *Plant* columns (its names in brackets): ``scoops_none`` no scoop
        ["0 scoops"], ``scoops_under`` 1 .. N-1 scoops ["1 scoop"], ``scoops_exact`` N scoops
        ["2 scoops"], ``scoops_over`` more than N ["3 or more"] (mutually exclusive, by the
        scoops made before the episode ended; together every rollout), ``tool_down`` (the scoop
        was put on the pad), ``flower_planted`` (only when some episode's instruction has the
        flower stage, field ``plant_flower``, True if absent) and ``success`` (exactly N scoops,
        tool down, flower planted if instructed; the paper merges the last two because its
        flower is only planted after the scoops). The labels name N when every episode has the
        same one; with N = 1 there is no ``scoops_under``.

        Examples:
            >>> episodes = [{"scoops": 2, "tool_down": True, "flower_planted": True,
            ...              "count_target": 2}]
            >>> [c.label for c in CountEnv.stage_columns(episodes)][:4]
            ['0 scoops', '1 scoop', '2 scoops', '3 or more']
            >>> [c.counts(episodes[0], True) for c in CountEnv.stage_columns(episodes)]
            [False, False, True, False, True, True, True]
            >>> short = [{**episodes[0], "flower_planted": False, "plant_flower": False}]
            >>> [c.key for c in CountEnv.stage_columns(short)][-2:]
            ['tool_down', 'success']
        """
        n = uniform(episodes, "count_target")
        if n is None:
            under, exact, over = "fewer than N scoops", "N scoops", "more than N scoops"
        else:
            n = int(n)
            under = "1 scoop" if n == 2 else f"1-{n - 1} scoops"
            exact = f"{n} scoop" + ("s" if n > 1 else "")
            over = f"{n + 1} or more"
        columns = [
            StageColumn("scoops_none", "0 scoops", lambda s, _: s["scoops"] == 0),
            StageColumn("scoops_under", under, lambda s, _: 1 <= s["scoops"] < s["count_target"]),
            StageColumn("scoops_exact", exact, lambda s, _: s["scoops"] == s["count_target"]),
            StageColumn("scoops_over", over, lambda s, _: s["scoops"] > s["count_target"]),
            field_column("tool_down", "scoop put down"),
            field_column("flower_planted", "flower planted"),
            success_column(),
        ]
        if n == 1:  # 1 .. N-1 scoops is no column
            columns = [c for c in columns if c.key != "scoops_under"]
        if not any(e.get("plant_flower", True) for e in episodes):
            columns = [c for c in columns if c.key != "flower_planted"]
        return columns
