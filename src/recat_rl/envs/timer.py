"""Interval timing (the paper's *pot timer*): put the pot on the stove, wait T s, add the pepper.

The grey pot is picked and placed on the dark stove; the wait starts when the pot rests on the
stove, released. The robot must then keep its gripper still for T seconds, in a static scene
(nothing shows the elapsed time), and the wait ends the first step the grasp point is more than
:data:`LEAVE_RADIUS` from where it was when the wait started. Then the red pepper is put into
the pot (released at most 2 cm above the pot's top, inside its rim), which ends the episode.
Success: pot on the stove, a wait within ``T +/- tolerance * T`` (default tolerance 0.1, i.e.
3 s +/- 0.3 s; the paper's real task is 30 s +/- 1 s), and the pepper in the pot (with the
take-off ending below: the pot taken off the stove).

Instruction: ``"put the pot on the stove, wait three seconds, then put the pepper in the pot"``;
durations of 2 to 10 whole seconds are supported. Default episode limit:
``260 / 15 + 2 * T`` s, i.e. ``260 + 15 * T * 2`` steps at 15 Hz. The instruction may end with
``"then take the pot off the stove"`` instead (:meth:`TimerEnv.make_instruction` with
``take_off=True``): after the wait the gripper closes on the pot where it let it go and lifts it
by :data:`TAKE_OFF_HEIGHT`, which ends the episode. The timing is the same; what follows it is a
grasp where the hand already is instead of a second pick-and-place of a small object, which is
the CPU studies' variant: it leaves the wait, not the pepper, as what a small policy has to
learn. The instruction may also name the pot as already gripped, ``"put the pot in the gripper
on the stove, ..."`` (``held=True``): the episode then starts with the gripper closed on the pot
where it rests (the arm starts there, not at a jittered home), so the first pick is done. The
wait is the same (nothing in the scene shows the time since the release); what goes is a grasp
of a small object found in a 32-pixel view, which the CPU studies' policies missed in 9 of 20
ReCAT rollouts of the quick table at 0de34f4 (they went to the stove with an empty gripper).

Stage fields (``info``): ``pot_on_stove``, ``wait_s`` (seconds waited so far, final once the
wait ended), ``left_wait``, ``wait_early`` / ``wait_late`` (left before / after the window),
``wait_ok``, ``pepper_in_pot``, ``pot_taken_off``, ``take_off`` (the instruction's last step is
taking the pot off), ``wait_target`` (T), and ``success``. Stage-table columns:
:meth:`TimerEnv.stage_columns`; the expert: :meth:`TimerEnv.expert_plan`.

Layout options for ``reset(options=...)``: ``stove_xy``, ``pot_xy``, ``pepper_xy``.

Examples:
    >>> env = TimerEnv(render_images=False)
    >>> _, info = env.reset(seed=0)
    >>> info["wait_target"], info["pot_on_stove"]
    (3.0, False)
    >>> env.close()
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from recat_rl.envs._assets import add_cylinder
from recat_rl.envs.base import PandaTaskEnv
from recat_rl.envs.experts import CLOSED, HOVER, OPEN, Planner
from recat_rl.envs.instructions import HELD, number_word, parse_number, starts_held
from recat_rl.envs.stages import StageColumn, Stages, field_column, success_column, uniform

SUPPORTED_SECONDS = range(2, 11)
STOVE_HALF = 0.06
STOVE_TOP = 0.01
POT_RADIUS, POT_HEIGHT = 0.03, 0.05
PEPPER_HALF = (0.015, 0.015, 0.02)
LEAVE_RADIUS = 0.03
TAKE_OFF_HEIGHT = 0.05
"""how far (m) above its resting height the held pot must be to count as taken off the stove"""
TAKE_OFF = "then take the pot off the stove"
PEPPER = "then put the pepper in the pot"


class TimerEnv(PandaTaskEnv):
    """Place the pot, wait T seconds with a still gripper, add the pepper (see the module doc)."""

    task: ClassVar[str] = "timer"
    stage_fields: ClassVar[dict[str, type]] = {
        "pot_on_stove": bool,
        "wait_s": float,
        "left_wait": bool,
        "wait_early": bool,
        "wait_late": bool,
        "wait_ok": bool,
        "pepper_in_pot": bool,
        "pot_taken_off": bool,
        "take_off": bool,
        "wait_target": float,
    }

    def __init__(self, *args: Any, tolerance: float = 0.1, **kwargs: Any) -> None:
        if not 0.0 < tolerance < 1.0:
            raise ValueError(f"tolerance: expected a fraction of T in (0, 1), got {tolerance!r}")
        self.tolerance = float(tolerance)
        super().__init__(*args, **kwargs)

    @classmethod
    def make_instruction(cls, seconds: int = 3, take_off: bool = False, held: bool = False) -> str:
        """The instruction to wait ``seconds``, then add the pepper (or take the pot off);
        ``held``: the episode starts with the pot gripped.

        Examples:
            >>> TimerEnv.make_instruction(8, take_off=True)
            'put the pot on the stove, wait eight seconds, then take the pot off the stove'
            >>> TimerEnv.make_instruction(8, take_off=True, held=True)[:35]
            'put the pot in the gripper on the s'
        """
        last = TAKE_OFF if take_off else PEPPER
        pot = f"the pot {HELD}" if held else "the pot"
        return f"put {pot} on the stove, wait {number_word(seconds)} seconds, {last}"

    def parse_instruction(self, instruction: str) -> None:
        self.wait_target = float(parse_number(instruction, "second", SUPPORTED_SECONDS))
        text = instruction.lower()
        if ("pepper" in text) == ("off the stove" in text):
            raise ValueError(
                f"instruction {instruction!r}: expected it to end with {PEPPER!r} or "
                f"{TAKE_OFF!r} (exactly one of them)"
            )
        self.take_off = "off the stove" in text
        self.start_held = starts_held(instruction)

    def step_limit(self) -> int:
        return self.steps(260 / 15 + 2 * self.wait_target)

    def build_scene(self, options: dict[str, Any]) -> None:
        spacing = {"stove_xy": 0.0, "pot_xy": 0.16, "pepper_xy": 0.12}
        given = {k: options.pop(k) for k in list(options) if k in spacing}
        xy = self.sample_layout(spacing, given)
        self.stove_xy, self.pot_xy, self.pepper_xy = xy["stove_xy"], xy["pot_xy"], xy["pepper_xy"]
        self.box(
            (STOVE_HALF, STOVE_HALF, STOVE_TOP / 2),
            (*self.stove_xy, STOVE_TOP / 2),
            (0.12, 0.12, 0.14, 1.0),
        )
        self.pot = add_cylinder(
            self.client,
            POT_RADIUS,
            POT_HEIGHT,
            (*self.pot_xy, POT_HEIGHT / 2),
            (0.45, 0.55, 0.7, 1.0),
            mass=0.2,
        )
        self.pepper = self.box(
            PEPPER_HALF, (*self.pepper_xy, PEPPER_HALF[2]), (0.85, 0.1, 0.1, 1.0), mass=0.03
        )
        self.arm.make_graspable(self.pot, grasp_width=2 * POT_RADIUS + 0.005)
        self.arm.make_graspable(self.pepper, grasp_width=0.04)
        if self.start_held:
            self.start_holding(self.pot, (*self.pot_xy, POT_HEIGHT / 2))
        self.pot_on_stove = False
        self.wait_start: int | None = None
        self.wait_anchor: np.ndarray | None = None
        self.wait_end: int | None = None
        self.pepper_in_pot = False
        self.pot_taken_off = False

    @property
    def wait_s(self) -> float:
        if self.wait_start is None:
            return 0.0
        end = self.t if self.wait_end is None else self.wait_end
        return (end - self.wait_start) / self.control_hz

    def update_stage(self) -> bool:
        held = self.arm.held
        pot = self.position(self.pot)
        on_stove = (
            held != self.pot
            and np.abs(pot[:2] - self.stove_xy).max() < STOVE_HALF
            and pot[2] < STOVE_TOP + POT_HEIGHT / 2 + 0.01
        )
        if self.wait_start is None and on_stove:
            self.pot_on_stove = True
            self.wait_start = self.t
            self.wait_anchor = self.arm.grasp_point()
        elif (
            self.wait_start is not None
            and self.wait_end is None
            and np.linalg.norm(self.arm.grasp_point() - self.wait_anchor) > LEAVE_RADIUS
        ):
            self.wait_end = self.t
        pepper = self.position(self.pepper)
        pot_top = pot[2] + POT_HEIGHT / 2
        self.pepper_in_pot = bool(
            held != self.pepper
            and np.linalg.norm(pepper[:2] - pot[:2]) < POT_RADIUS
            and pot_top < pepper[2] < pot_top + PEPPER_HALF[2] + 0.02
        )
        self.pot_taken_off = bool(
            self.pot_on_stove
            and held == self.pot
            and pot[2] > STOVE_TOP + POT_HEIGHT / 2 + TAKE_OFF_HEIGHT
        )
        return self.finished

    @property
    def finished(self) -> bool:
        """Whether the instruction's last step is done: the pot taken off, or the pepper in it."""
        return self.pot_taken_off if self.take_off else self.pepper_in_pot

    def stage(self) -> dict[str, Any]:
        left = self.wait_end is not None
        window = self.tolerance * self.wait_target + 1e-9  # inclusive, whatever the rounding
        wait = self.wait_s
        return {
            "pot_on_stove": self.pot_on_stove,
            "wait_s": wait,
            "left_wait": left,
            "wait_early": left and wait < self.wait_target - window,
            "wait_late": (left and wait > self.wait_target + window)
            or (not left and wait > self.wait_target + window),
            "wait_ok": left and abs(wait - self.wait_target) <= window,
            "pepper_in_pot": self.pepper_in_pot,
            "pot_taken_off": self.pot_taken_off,
            "take_off": self.take_off,
            "wait_target": self.wait_target,
        }

    @property
    def success(self) -> bool:
        stage = self.stage()
        return bool(stage["pot_on_stove"] and stage["wait_ok"] and self.finished)

    def expert_plan(self, plan: Planner) -> None:
        """Pot to the stove (lifted from where it rests, or picked there first), keep still for
        T (label ``"wait"``), pepper into the pot (or the pot gripped again and lifted off the
        stove)."""
        if self.start_held:
            plan.go(*self.pot_xy, HOVER, CLOSED, 10)
        else:
            plan.pick(self.pot_xy, POT_HEIGHT / 2)
        stove_z = STOVE_TOP + POT_HEIGHT / 2 + 0.004
        plan.go(*self.stove_xy, HOVER, CLOSED, 18)
        plan.go(*self.stove_xy, stove_z, CLOSED, 10)
        plan.go(*self.stove_xy, stove_z, OPEN, 3)
        # the wait starts at the release (end of opening) and ends ~3 steps into the next move
        wait = self.steps(self.wait_target) - round(4 * plan.rate)
        if self.take_off:  # closing the hand keeps it still: part of the wait
            close = max(1, round(3 * plan.rate))
            plan.hold(wait - close, label="wait")
            plan.hold(close, width=CLOSED)
            plan.go(*self.stove_xy, HOVER, CLOSED, 10)
            return
        plan.hold(wait, label="wait")
        plan.pick(self.pepper_xy, PEPPER_HALF[2])
        pot_top = STOVE_TOP + POT_HEIGHT
        plan.place(self.stove_xy, pot_top + PEPPER_HALF[2] + 0.01)
        plan.go(*self.stove_xy, HOVER, OPEN, 4)

    @classmethod
    def progress_caption(cls, stages: Stages) -> str:
        """``"waited: <s> s of <target> s"``."""
        return f"waited: {stages['wait_s']:.1f} s of {stages['wait_target']:g} s"

    @classmethod
    def stage_columns(cls, episodes: Sequence[Stages]) -> list[StageColumn]:
        """The paper's *Pot timer* columns (its names in brackets): ``pot_on_stove``,
        ``wait_early`` ["No wait": left the wait before the window], ``wait_late`` ["Wrong
        wait": left after the window, or still waiting past it], ``wait_ok`` ["~30 s wait",
        labelled with T when every episode has the same one], ``pepper_in_pot`` (or
        ``pot_taken_off`` when no episode's instruction asks for the pepper; both when some do),
        ``success``.

        Examples:
            >>> [c.label for c in TimerEnv.stage_columns([{"wait_target": 3.0}])][3:5]
            ['≈3 s wait', 'pepper in the pot']
            >>> [c.label for c in TimerEnv.stage_columns([{"take_off": True}])][4]
            'pot taken off'
            >>> len(TimerEnv.stage_columns([])), len(TimerEnv.stage_columns([{}, {"take_off": True}]))
            (6, 7)
        """
        t = uniform(episodes, "wait_target")
        wait = "correct wait" if t is None else f"≈{float(t):g} s wait"
        take_off = [bool(e.get("take_off", False)) for e in episodes]
        finish = []
        if not all(take_off) or not take_off:  # no episodes: the paper's pepper column
            finish.append(field_column("pepper_in_pot", "pepper in the pot"))
        if any(take_off):
            finish.append(field_column("pot_taken_off", "pot taken off"))
        return [
            field_column("pot_on_stove", "pot on stove"),
            field_column("wait_early", "no wait (left early)"),
            field_column("wait_late", "wrong wait (late)"),
            field_column("wait_ok", wait),
            *finish,
            success_column(),
        ]
