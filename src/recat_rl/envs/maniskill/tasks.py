"""ReCAT's memory tasks as ManiSkill3 tasks (``BaseEnv``, ManiSkill's table scene and Panda).

Every task runs batched over ManiSkill's parallel scenes (torch tensors ``[num_envs]``, CPU or
GPU simulation). The Panda (``panda_wristcam``) is driven by end-effector position deltas
(``pd_ee_delta_pos``: ``action = (dx, dy, dz, gripper)`` in ``[-1, 1]``, a unit being 10 cm
per control step at 20 Hz; gripper -1 closes, +1 opens). Cameras: ``side`` (fixed, looking at
the table) and ``wrist`` (ManiSkill's ``hand_camera``), both 128 px unless ``image_size`` is
given to :func:`recat_rl.envs.maniskill.make_env`. The tool centre point (TCP) "touches" a
zone when it is within the zone's square (half side :data:`ZONE_HALF`) at most
:data:`TOUCH_Z` above the table. Zones are visual-only patches on the table.

- ``RecatCount-v1`` (counting): a *scoop* is a touch of the brown source zone followed by a
  touch of the green pot zone; after exactly N scoops the TCP touches the grey rest zone. The
  scene is the same after every scoop: only memory tells whether to scoop again. Stage fields:
  ``scoops``, ``count_target`` (N), ``finished``. Success: finished with ``scoops == N``.
  Instruction ``"scoop soil from the bin into the pot two times, then rest at the pad"``
  (1 to 5; digits or words). Limit: ``100 + 80 N`` steps.
- ``RecatTimer-v1`` (interval timing): touch the dark stove zone (the wait starts), keep the
  TCP within :data:`LEAVE_RADIUS` for T seconds, then touch the red pepper zone. Stage fields:
  ``on_stove``, ``wait_s``, ``left_wait``, ``wait_early``, ``wait_late``, ``wait_ok`` (left
  within ``T +/- 0.1 T``), ``finished``, ``wait_target`` (T). Success: finished with
  ``wait_ok``. Instruction ``"touch the stove, wait three seconds, then touch the pepper"``
  (2 to 4 s). Limit: ``150 + 40 T`` steps.
- ``RecatRecall-v1`` (spatial recall): pick the yellow cube from its unmarked start, put it on
  the white plate and release it, then put it back where it was. Stage fields: ``on_plate``,
  ``returned``, ``return_error`` (m; -1 before the return), ``returned_right``,
  ``returned_wrong``. Success: returned within :data:`RETURN_RADIUS` of the start. Limit: 300
  steps.

An episode terminates at success or failure (a finished count/wait that is wrong, a wrong
return). ``reward_mode="sparse"`` (the default): 1 at success, -1 at failure.

Examples:
    >>> import gymnasium as gym
    >>> from recat_rl.envs.maniskill.env import import_maniskill
    >>> import_maniskill()
    >>> env = gym.make("RecatCount-v1", obs_mode="state", instruction="scoop three times")
    >>> _, info = env.reset(seed=0)
    >>> int(info["scoops"]), int(info["count_target"]), bool(info["success"])
    (0, 3, False)
    >>> env.close()
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import sapien_utils
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose

from recat_rl.envs.instructions import parse_number
from recat_rl.envs.maniskill.experts import CLOSED, HOVER, OPEN, Target, jitter, touch
from recat_rl.envs.stages import StagedTask

ZONE_HALF = 0.04
TOUCH_Z = 0.05
LEAVE_RADIUS = 0.03
CUBE_HALF = 0.02
PLATE_RADIUS = 0.06
RETURN_RADIUS = 0.03
XY_LOW, XY_HIGH = (-0.12, -0.2), (0.12, 0.2)
MIN_GAP = 0.13  # minimum distance between zone centres


def sample_layout(count: int, n: int, device) -> torch.Tensor:
    """``count`` zone centres per scene, ``[n, count, 2]``, pairwise at least ``MIN_GAP`` apart
    (rejection sampling with ``torch.rand``, so ManiSkill's episode seed fixes the layout)."""
    low = torch.tensor(XY_LOW, device=device)
    high = torch.tensor(XY_HIGH, device=device)
    xy = torch.empty(n, count, 2, device=device)
    for row in range(n):
        while True:
            cand = low + torch.rand(count, 2, device=device) * (high - low)
            gaps = torch.cdist(cand, cand) + torch.eye(count, device=device)
            if count == 1 or gaps.min() >= MIN_GAP:
                xy[row] = cand
                break
    return xy


class ReCATTask(BaseEnv, StagedTask, abc.ABC):
    """Base of the ReCAT ManiSkill tasks: table scene, Panda, zones, stage bookkeeping; each
    task holds its stage fields, its stage-table columns (the default of
    :class:`~recat_rl.envs.stages.StagedTask`: its boolean fields, then success) and its
    expert's plan (:meth:`expert_plan`)."""

    SUPPORTED_ROBOTS: ClassVar[list[str]] = ["panda_wristcam"]
    SUPPORTED_REWARD_MODES: ClassVar[tuple[str, ...]] = ("sparse", "none")
    camera_keys: ClassVar[dict[str, str]] = {"side": "side", "hand_camera": "wrist"}
    takes_instruction: ClassVar[bool] = True
    zones: ClassVar[dict[str, tuple[float, float, float, float]]] = {}  # name -> rgba
    default_instruction: ClassVar[str] = ""

    def __init__(self, *args: Any, instruction: str | None = None, **kwargs: Any) -> None:
        self.instruction = instruction or self.default_instruction
        self.parse_instruction(self.instruction)
        kwargs.setdefault("robot_uids", "panda_wristcam")
        kwargs.setdefault("control_mode", "pd_ee_delta_pos")
        kwargs.setdefault("reward_mode", "sparse")
        super().__init__(*args, **kwargs)

    # -- task hooks -----------------------------------------------------------------------------
    @classmethod
    @abc.abstractmethod
    def step_limit(cls, instruction: str | None) -> int:
        """The episode length (steps) for ``instruction`` (``None``: the default one)."""

    @abc.abstractmethod
    def parse_instruction(self, instruction: str) -> None:
        """Read the task parameter from ``instruction``; ``ValueError`` if unsupported."""

    @abc.abstractmethod
    def reset_stage(self, env_idx: torch.Tensor) -> None:
        """Reset the stage state of the scenes ``env_idx``."""

    @abc.abstractmethod
    def update_stage(self) -> None:
        """Update the stage state after a control step (all scenes)."""

    @abc.abstractmethod
    def outcome(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(success, fail)``, bool ``[num_envs]``."""

    @abc.abstractmethod
    def stage(self) -> dict[str, torch.Tensor]:
        """The stage fields, ``[num_envs]`` each."""

    @abc.abstractmethod
    def expert_plan(self, rng: np.random.Generator) -> list[Target]:
        """The scripted expert's targets for the episode just reset (one scene; see
        :mod:`recat_rl.envs.maniskill.experts`), with its hold durations drawn from ``rng``."""

    # -- scene ----------------------------------------------------------------------------------
    @property
    def _default_sensor_configs(self):
        pose = sapien_utils.look_at(eye=[0.35, 0.0, 0.55], target=[-0.05, 0.0, 0.0])
        return [CameraConfig("side", pose, 128, 128, np.pi / 2, 0.01, 100)]

    @property
    def _default_human_render_camera_configs(self):
        pose = sapien_utils.look_at(eye=[0.6, 0.5, 0.6], target=[0.0, 0.0, 0.1])
        return CameraConfig("render_camera", pose, 256, 256, 1, 0.01, 100)

    def _load_agent(self, options: dict):
        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_scene(self, options: dict):
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=0.02)
        self.table_scene.build()
        self.zone_actors = {
            name: actors.build_box(
                self.scene,
                half_sizes=[ZONE_HALF, ZONE_HALF, 0.002],
                color=list(rgba),
                name=name,
                body_type="kinematic",
                add_collision=False,
                initial_pose=sapien.Pose(p=[0, 0, 0.002]),
            )
            for name, rgba in self.zones.items()
        }
        self.load_objects()

    def load_objects(self) -> None:
        """Extra objects of a task (none by default)."""

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        with torch.device(self.device):
            self.table_scene.initialize(env_idx)
            n = len(env_idx)
            names = self.layout_names()
            xy = sample_layout(len(names), n, self.device)
            if not hasattr(self, "layout"):
                self.layout = torch.zeros(self.num_envs, len(names), 2, device=self.device)
            self.layout[env_idx] = xy
            for i, name in enumerate(names):
                if name in self.zone_actors:
                    p = torch.zeros(n, 3)
                    p[:, :2], p[:, 2] = xy[:, i], 0.002
                    self.zone_actors[name].set_pose(Pose.create_from_pq(p))
            self.place_objects(env_idx, xy)
            self.reset_stage(env_idx)

    def layout_names(self) -> list[str]:
        """The names of the sampled positions (zones first, then objects)."""
        return list(self.zones)

    def place_objects(self, env_idx: torch.Tensor, xy: torch.Tensor) -> None:
        """Place the extra objects of a task (none by default)."""

    def xy(self, name: str) -> torch.Tensor:
        """The table position ``[num_envs, 2]`` of a zone or object start."""
        return self.layout[:, self.layout_names().index(name)]

    def expert_xy(self, name: str) -> tuple[float, float]:
        """The table position of a zone or object start in the first scene (for the expert)."""
        x, y = self.xy(name)[0].tolist()
        return x, y

    def touching(self, name: str) -> torch.Tensor:
        """Whether the TCP touches zone ``name`` (see the module docstring), ``[num_envs]``."""
        tcp = self.agent.tcp.pose.p
        inside = (tcp[:, :2] - self.xy(name)).abs().amax(-1) < ZONE_HALF
        return inside & (tcp[:, 2] < TOUCH_Z)

    # -- the step -------------------------------------------------------------------------------
    def _step_action(self, action):
        action = super()._step_action(action)
        self.update_stage()
        return action

    def evaluate(self) -> dict:
        success, fail = self.outcome()
        return {"success": success, "fail": fail, **self.stage()}

    def _get_obs_extra(self, info: dict):
        obs = {"tcp_pose": self.agent.tcp.pose.raw_pose}
        if "state" in self.obs_mode:
            obs["layout"] = self.layout.reshape(self.num_envs, -1)
        return obs


@register_env("RecatCount-v1", max_episode_steps=260)
class CountTask(ReCATTask):
    """Scoop exactly N times, then rest (see the module docstring)."""

    zones: ClassVar[dict] = {
        "source": (0.4, 0.22, 0.1, 1.0),
        "pot": (0.1, 0.6, 0.2, 1.0),
        "rest": (0.55, 0.55, 0.55, 1.0),
    }
    stage_fields: ClassVar[dict[str, type]] = {
        "scoops": int,
        "count_target": int,
        "finished": bool,
    }
    default_instruction = "scoop soil from the bin into the pot two times, then rest at the pad"

    @classmethod
    def step_limit(cls, instruction: str | None) -> int:
        return 100 + 80 * cls.count_of(instruction or cls.default_instruction)

    @staticmethod
    def count_of(instruction: str) -> int:
        """N of an instruction ("... two times" or "... 2 scoops")."""
        text = instruction.replace("times", "scoops").replace("time", "scoop")
        return parse_number(text, "scoop", range(1, 6))

    def parse_instruction(self, instruction: str) -> None:
        self.count_target = self.count_of(instruction)

    def reset_stage(self, env_idx: torch.Tensor) -> None:
        if not hasattr(self, "scoops"):
            self.scoops = torch.zeros(self.num_envs, dtype=torch.int64, device=self.device)
            self.filled = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
            self.finished = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
        self.scoops[env_idx] = 0
        self.filled[env_idx] = False
        self.finished[env_idx] = False

    def update_stage(self) -> None:
        pot = self.touching("pot") & self.filled
        self.scoops += pot.long()
        self.filled = (self.filled & ~pot) | self.touching("source")
        self.finished |= self.touching("rest")

    def outcome(self):
        exact = self.scoops == self.count_target
        return self.finished & exact, self.finished & ~exact

    def stage(self):
        target = torch.full_like(self.scoops, self.count_target)
        return {"scoops": self.scoops.clone(), "count_target": target, "finished": self.finished}

    def expert_plan(self, rng: np.random.Generator) -> list[Target]:
        """N touches of the source then the pot, then a touch of the rest zone."""
        plan: list[Target] = []
        for _ in range(self.count_target):
            touch(plan, self.expert_xy("source"), CLOSED, TOUCH_Z - 0.02, jitter(rng, 2))
            touch(plan, self.expert_xy("pot"), CLOSED, TOUCH_Z - 0.02, jitter(rng, 2))
        touch(plan, self.expert_xy("rest"), CLOSED, TOUCH_Z - 0.02)
        return plan


@register_env("RecatTimer-v1", max_episode_steps=310)
class TimerTask(ReCATTask):
    """Touch the stove, wait T seconds still, touch the pepper (see the module docstring)."""

    zones: ClassVar[dict] = {"stove": (0.1, 0.1, 0.12, 1.0), "pepper": (0.85, 0.1, 0.1, 1.0)}
    stage_fields: ClassVar[dict[str, type]] = {
        "on_stove": bool,
        "wait_s": float,
        "left_wait": bool,
        "wait_early": bool,
        "wait_late": bool,
        "wait_ok": bool,
        "finished": bool,
        "wait_target": float,
    }
    tolerance = 0.1
    default_instruction = "touch the stove, wait three seconds, then touch the pepper"

    @classmethod
    def step_limit(cls, instruction: str | None) -> int:
        text = instruction or cls.default_instruction
        return 150 + 40 * parse_number(text, "second", range(2, 5))

    def parse_instruction(self, instruction: str) -> None:
        self.wait_target = float(parse_number(instruction, "second", range(2, 5)))

    def reset_stage(self, env_idx: torch.Tensor) -> None:
        if not hasattr(self, "wait_steps"):
            zeros = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
            self.on_stove, self.left_wait, self.finished = zeros, zeros.clone(), zeros.clone()
            self.wait_steps = torch.zeros(self.num_envs, dtype=torch.int64, device=self.device)
            self.anchor = torch.zeros(self.num_envs, 3, device=self.device)
        for t in (self.on_stove, self.left_wait, self.finished):
            t[env_idx] = False
        self.wait_steps[env_idx] = 0

    def update_stage(self) -> None:
        tcp = self.agent.tcp.pose.p
        start = ~self.on_stove & self.touching("stove")
        self.anchor = torch.where(start[:, None], tcp, self.anchor)
        self.on_stove |= start
        waiting = self.on_stove & ~self.left_wait & ~start
        left = waiting & (torch.linalg.norm(tcp - self.anchor, dim=-1) > LEAVE_RADIUS)
        self.left_wait |= left
        self.wait_steps += (waiting & ~left).long()
        self.finished |= self.left_wait & self.touching("pepper")

    @property
    def wait_s(self) -> torch.Tensor:
        return self.wait_steps.float() / self.control_freq

    def outcome(self):
        ok = self.stage()["wait_ok"]
        return self.finished & ok, self.finished & ~ok

    def stage(self):
        wait, window = self.wait_s, self.tolerance * self.wait_target
        late = wait > self.wait_target + window
        return {
            "on_stove": self.on_stove.clone(),
            "wait_s": wait,
            "left_wait": self.left_wait.clone(),
            "wait_early": self.left_wait & (wait < self.wait_target - window),
            "wait_late": late,
            "wait_ok": self.left_wait & ~late & (wait >= self.wait_target - window),
            "finished": self.finished.clone(),
            "wait_target": torch.full_like(wait, self.wait_target),
        }

    def expert_plan(self, rng: np.random.Generator) -> list[Target]:
        """Touch the stove and stay there exactly ``T * control_freq`` steps, touch the pepper."""
        plan: list[Target] = []
        stove = self.expert_xy("stove")
        plan.append(Target((*stove, HOVER), CLOSED, jitter(rng, 2), tol=0.02))
        # the wait starts at the first touch and runs while the TCP stays put
        wait = round(self.wait_target * self.control_freq)
        plan.append(Target((*stove, TOUCH_Z - 0.02), CLOSED, wait))
        plan.append(Target((*stove, HOVER), CLOSED, tol=0.02))
        touch(plan, self.expert_xy("pepper"), CLOSED, TOUCH_Z - 0.02)
        return plan


@register_env("RecatRecall-v1", max_episode_steps=300)
class RecallTask(ReCATTask):
    """The cube to the plate and back to its unmarked start (see the module docstring)."""

    zones: ClassVar[dict] = {}
    stage_fields: ClassVar[dict[str, type]] = {
        "on_plate": bool,
        "returned": bool,
        "return_error": float,
        "returned_right": bool,
        "returned_wrong": bool,
    }
    default_instruction = "put the cube on the plate, then put it back where it was"

    @classmethod
    def step_limit(cls, instruction: str | None) -> int:
        return 300

    def parse_instruction(self, instruction: str) -> None:
        if not isinstance(instruction, str) or "cube" not in instruction.lower():
            raise ValueError(
                f"instruction {instruction!r}: expected an instruction about the cube, e.g. "
                f"{self.default_instruction!r}"
            )

    def layout_names(self) -> list[str]:
        return ["plate", "start"]

    def load_objects(self) -> None:
        self.plate = actors.build_cylinder(
            self.scene,
            radius=PLATE_RADIUS,
            half_length=0.002,
            color=[0.95, 0.95, 0.95, 1.0],
            name="plate",
            body_type="kinematic",
            add_collision=False,
            initial_pose=sapien.Pose(p=[0, 0, 0.002], q=[0.7071068, 0, 0.7071068, 0]),
        )
        self.cube = actors.build_cube(
            self.scene,
            half_size=CUBE_HALF,
            color=[0.95, 0.85, 0.2, 1.0],
            name="cube",
            initial_pose=sapien.Pose(p=[0, 0, CUBE_HALF]),
        )

    def place_objects(self, env_idx: torch.Tensor, xy: torch.Tensor) -> None:
        n = len(env_idx)
        plate = torch.zeros(n, 3)
        plate[:, :2], plate[:, 2] = xy[:, 0], 0.002
        upright = torch.tensor([0.7071068, 0, 0.7071068, 0]).expand(n, 4)
        self.plate.set_pose(Pose.create_from_pq(plate, upright))
        cube = torch.zeros(n, 3)
        cube[:, :2], cube[:, 2] = xy[:, 1], CUBE_HALF
        self.cube.set_pose(Pose.create_from_pq(cube))

    def reset_stage(self, env_idx: torch.Tensor) -> None:
        if not hasattr(self, "on_plate"):
            zeros = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
            self.on_plate, self.returned = zeros, zeros.clone()
            self.return_error = torch.full((self.num_envs,), -1.0, device=self.device)
        self.on_plate[env_idx] = False
        self.returned[env_idx] = False
        self.return_error[env_idx] = -1.0

    def update_stage(self) -> None:
        cube = self.cube.pose.p
        released = ~self.agent.is_grasping(self.cube) & (cube[:, 2] < CUBE_HALF + 0.01)
        over_plate = torch.linalg.norm(cube[:, :2] - self.xy("plate"), dim=-1) < PLATE_RADIUS
        back = self.on_plate & ~self.returned & released & ~over_plate
        self.on_plate |= released & over_plate
        error = torch.linalg.norm(cube[:, :2] - self.xy("start"), dim=-1)
        self.return_error = torch.where(back, error, self.return_error)
        self.returned |= back

    def outcome(self):
        right = self.returned & (self.return_error <= RETURN_RADIUS)
        return right, self.returned & ~right

    def stage(self):
        success, fail = self.outcome()
        return {
            "on_plate": self.on_plate.clone(),
            "returned": self.returned.clone(),
            "return_error": self.return_error.clone(),
            "returned_right": success,
            "returned_wrong": fail,
        }

    def expert_plan(self, rng: np.random.Generator) -> list[Target]:
        """Carry the cube from its start to the plate, release it, carry it back."""
        plan: list[Target] = []
        grasp_z = CUBE_HALF - 0.005

        def carry(src, dst) -> None:
            plan.append(Target((*src, HOVER), OPEN, tol=0.02))
            plan.append(Target((*src, grasp_z), OPEN, jitter(rng, 2), tol=0.005))
            plan.append(Target((*src, grasp_z), CLOSED, 6, tol=0.02))
            plan.append(Target((*src, HOVER), CLOSED, tol=0.02))
            plan.append(Target((*dst, HOVER), CLOSED, jitter(rng, 2), tol=0.01))
            plan.append(Target((*dst, grasp_z + 0.01), CLOSED, tol=0.005))
            plan.append(Target((*dst, grasp_z + 0.01), OPEN, 6, tol=0.02))
            plan.append(Target((*dst, HOVER), OPEN, tol=0.02))

        start, plate = self.expert_xy("start"), self.expert_xy("plate")
        carry(start, plate)
        carry(plate, start)
        return plan


TASKS: dict[str, type[ReCATTask]] = {
    "RecatCount-v1": CountTask,
    "RecatTimer-v1": TimerTask,
    "RecatRecall-v1": RecallTask,
}
"""ReCAT's ManiSkill tasks by ManiSkill id."""
