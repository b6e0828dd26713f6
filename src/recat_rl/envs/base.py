"""The shared gymnasium environment of the Panda memory tasks.

Every task is a :class:`PandaTaskEnv` subclass, one module, that owns its whole story: it
builds its scene, parses its instruction, updates its stage fields after each control step,
plans its scripted expert (:meth:`PandaTaskEnv.expert_plan`, run by
:func:`recat_rl.envs.experts.make_expert`) and declares the columns of its stage-wise table
(:meth:`~recat_rl.envs.stages.StagedTask.stage_columns`, read by evaluation); its entry in
:data:`recat_rl.envs.registry.TASKS` names it. The base class fixes the interface:

- observation (a ``Dict`` space close to TorchRL's VLA layout): ``observation/image/side`` and
  ``observation/image/wrist`` uint8 ``[3, H, W]`` (``H = W = image_size``, default 64),
  ``observation/proprio`` float32 ``[8]`` (7 joint positions + gripper width; TorchRL's gym
  wrapper renames any ``state`` key, so :func:`recat_rl.envs.make_env` renames ``proprio`` to
  the VLA key ``("observation", "state")``), and ``language_instruction`` (text);
- action: float32 ``[8]``, absolute joint position targets + gripper width, clipped to the
  limits (see :mod:`recat_rl.envs.robot`); the action is held for one control period
  (``1 / control_hz`` s, default 15 Hz) of ``240 / control_hz`` physics steps at 240 Hz, in
  which the joints move towards the targets at their velocity limits;
- reward: 1.0 at the step the task succeeds, else 0.0; ``terminated`` when the task reaches a
  final outcome (success or an irrecoverable mistake), ``truncated`` after ``max_steps``;
- ``info``: the task's stage fields (:attr:`stage_fields`) and ``success``.

With ``render_images=False`` the images are all zeros (same spaces), for fast state-only runs.
``reset(options={"instruction": ...})`` switches the instruction for one episode; other option
keys are task layout overrides (documented per task) for constructed test cases.
``layout_seed`` fixes the nominal scene: the same object positions at every reset, except the
task's memory cue (:attr:`PandaTaskEnv.cue_positions`, e.g. the sponge's start), which stays
random. ``layout_jitter`` (m, default 0) makes it a narrow distribution drawn from the reset
seed: every non-cue object of the nominal scene moves by up to ``layout_jitter`` along x and y,
and the arm starts with its grasp point moved by up to ``layout_jitter`` along x, y and z from
home (:meth:`PandaTaskEnv.start_posture`); so every reset seed gives its own start state.
``cue_slots`` (with ``layout_seed``; default None) narrows the cue too: the nominal scene gets
that many cue positions, and each reset seed puts the cue at one of them, chosen uniformly (not
jittered: which slot is what the policy must remember). A small CPU budget then learns to reach
a few places instead of the whole table, and a policy without memory still has to guess among
``cue_slots`` places (success about ``1 / cue_slots``); tasks without a positional cue (count,
timer) are unaffected.
Tasks give their durations in seconds and convert them with :meth:`PandaTaskEnv.steps`, so that
``control_hz`` changes how many (and how long) actions an episode has, not its duration.

Examples:
    >>> from recat_rl.envs.pick_place import PickPlaceEnv
    >>> env = PickPlaceEnv(image_size=32)
    >>> obs, info = env.reset(seed=0)
    >>> obs["observation"]["image"]["wrist"].shape, obs["observation"]["proprio"].dtype
    ((3, 32, 32), dtype('float32'))
    >>> obs, reward, terminated, truncated, info = env.step(env.arm.commanded)
    >>> reward, terminated, truncated, env.max_steps
    (0.0, False, False, 150)
    >>> env.close()
"""

from __future__ import annotations

import abc
import string
import warnings
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium as gym
import numpy as np
import pybullet as p

from recat_rl.envs._assets import add_box
from recat_rl.envs._layout import XY_HIGH, XY_LOW, jitter_layout, sample_layout
from recat_rl.envs.camera import CAMERAS, side_image, wrist_image
from recat_rl.envs.robot import ACTION_HIGH, ACTION_LOW, HOME, MAX_WIDTH, Panda
from recat_rl.envs.stages import StagedTask

HELD_WIDTH = 0.04
"""the fingers' width at a held start (closed below the grasp width of every held object)"""

if TYPE_CHECKING:
    from recat_rl.envs.experts import Planner

SIM_HZ = 240


class PandaTaskEnv(gym.Env, StagedTask, abc.ABC):
    """Base class of the Panda tasks; see the module docstring for the contract."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 15}
    task: ClassVar[str] = ""
    """the task's short name, its key in :data:`recat_rl.envs.registry.TASKS`"""
    cue_positions: ClassVar[tuple[str, ...]] = ()
    """layout names that stay random under ``layout_seed`` (the memory cue of the task)"""

    def __init__(
        self,
        instruction: str | None = None,
        image_size: int = 64,
        render_images: bool = True,
        control_hz: float = 15.0,
        max_steps: int | None = None,
        render_mode: str | None = None,
        layout_seed: int | None = None,
        layout_jitter: float = 0.0,
        cue_slots: int | None = None,
    ) -> None:
        if not isinstance(image_size, int) or not 16 <= image_size <= 512:
            raise ValueError(f"image_size: expected an int in [16, 512], got {image_size!r}")
        if not SIM_HZ % control_hz == 0 or control_hz <= 0:
            raise ValueError(f"control_hz: expected a divisor of {SIM_HZ}, got {control_hz!r}")
        self.image_size = image_size
        self.render_images = render_images
        self.control_hz = float(control_hz)
        self.substeps = int(SIM_HZ // control_hz)
        if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
            raise ValueError(f"max_steps: expected a positive int or None, got {max_steps!r}")
        self._max_steps = max_steps
        if layout_seed is not None and (not isinstance(layout_seed, int) or layout_seed < 0):
            raise ValueError(
                f"layout_seed: expected a non-negative int or None, got {layout_seed!r}"
            )
        self.layout_seed = layout_seed
        if not isinstance(layout_jitter, float | int) or not 0.0 <= layout_jitter <= 0.1:
            raise ValueError(f"layout_jitter: expected metres in [0, 0.1], got {layout_jitter!r}")
        self.layout_jitter = float(layout_jitter)
        if cue_slots is not None and (
            isinstance(cue_slots, bool) or not isinstance(cue_slots, int) or not 2 <= cue_slots <= 6
        ):
            raise ValueError(f"cue_slots: expected an int in [2, 6] or None, got {cue_slots!r}")
        if cue_slots is not None and layout_seed is None:
            raise ValueError(
                "cue_slots: the cue's slots belong to a nominal scene; give a layout_seed too "
                "(or leave cue_slots at None for a fully random scene)"
            )
        self.cue_slots = cue_slots
        self.home = HOME
        self.render_mode = render_mode
        self.default_instruction = instruction or self.make_instruction()
        self.parse_instruction(self.default_instruction)  # fail early on a bad instruction
        self.instruction = self.default_instruction
        image = gym.spaces.Box(0, 255, (3, image_size, image_size), np.uint8)
        self.observation_space = gym.spaces.Dict(
            {
                "observation": gym.spaces.Dict(
                    {
                        "image": gym.spaces.Dict({c: image for c in CAMERAS}),
                        "proprio": gym.spaces.Box(
                            np.append(ACTION_LOW[:7], 0.0).astype(np.float32),
                            np.append(ACTION_HIGH[:7], MAX_WIDTH).astype(np.float32),
                            dtype=np.float32,
                        ),
                    }
                ),
                "language_instruction": gym.spaces.Text(
                    256, min_length=1, charset=string.printable
                ),
            }
        )
        self.action_space = gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        self.client = p.connect(p.DIRECT)
        self.arm: Panda | None = None
        self.t = 0
        self._ended = False

    # -- task hooks ----------------------------------------------------------------------------
    @abc.abstractmethod
    def make_instruction(self) -> str:
        """The default instruction of the task."""

    @abc.abstractmethod
    def parse_instruction(self, instruction: str) -> None:
        """Read the task parameters from ``instruction``; raise ``ValueError`` if unsupported."""

    @abc.abstractmethod
    def step_limit(self) -> int:
        """The default episode length (steps) for the parsed instruction."""

    @abc.abstractmethod
    def build_scene(self, options: dict[str, Any]) -> None:
        """Create the task objects at (random or given) positions."""

    @abc.abstractmethod
    def update_stage(self) -> bool:
        """Update the stage fields after a control step; return ``True`` when terminal."""

    @abc.abstractmethod
    def stage(self) -> dict[str, Any]:
        """The current stage fields (keys of :attr:`stage_fields`)."""

    @property
    @abc.abstractmethod
    def success(self) -> bool: ...

    @abc.abstractmethod
    def expert_plan(self, plan: Planner) -> None:
        """Append the scripted expert's waypoints for this episode to ``plan`` (called right
        after ``reset``; read the privileged layout and the parsed instruction)."""

    # -- helpers for the tasks ------------------------------------------------------------------
    @property
    def max_steps(self) -> int:
        """Steps before truncation: the ``max_steps`` argument, else the task's limit."""
        return self.step_limit() if self._max_steps is None else self._max_steps

    def steps(self, seconds: float) -> int:
        """The number of control steps (at least 1) closest to ``seconds``."""
        return max(1, round(seconds * self.control_hz))

    @property
    def time_s(self) -> float:
        """Seconds since the episode start."""
        return self.t / self.control_hz

    def position(self, body: int) -> np.ndarray:
        return np.array(p.getBasePositionAndOrientation(body, physicsClientId=self.client)[0])

    def sample_layout(
        self,
        spacing: dict[str, float],
        given: dict[str, Any],
        low: tuple[float, float] = XY_LOW,
        high: tuple[float, float] = XY_HIGH,
    ) -> dict[str, np.ndarray]:
        """Object positions for :meth:`build_scene` (see :func:`~recat_rl.envs._layout.sample_layout`).

        With ``layout_seed`` the nominal scene is the same at every reset: the positions are
        drawn from a generator seeded with ``layout_seed``, then moved by up to
        ``layout_jitter`` (:func:`~recat_rl.envs._layout.jitter_layout`, from the reset seed;
        ``given`` positions stay), except the task's :attr:`cue_positions` (what the policy must
        remember, e.g. the sponge's start), which stay random, drawn last and kept at the
        largest spacing from the fixed ones; with ``cue_slots`` each cue takes one of that many
        positions drawn with the nominal scene (at that spacing from it and from each other),
        chosen per reset seed.
        """
        if self.layout_seed is None:
            return sample_layout(self.np_random, spacing, given, low, high)
        fixed = {k: d for k, d in spacing.items() if k not in self.cue_positions}
        scene = sample_layout(np.random.default_rng(self.layout_seed), fixed, given, low, high)
        if self.layout_jitter > 0:
            scene = jitter_layout(self.np_random, scene, fixed, self.layout_jitter, tuple(given))
        widest = max(spacing.values())
        cues = {k: widest for k in spacing if k in self.cue_positions}
        if self.cue_slots is None:
            return sample_layout(self.np_random, {**fixed, **cues}, {**scene, **given}, low, high)
        nominal = {**fixed, **{f"{k}/{i}": widest for k in cues for i in range(self.cue_slots)}}
        slots = sample_layout(np.random.default_rng(self.layout_seed), nominal, given, low, high)
        chosen = {k: slots[f"{k}/{self.np_random.integers(self.cue_slots)}"] for k in cues}
        return {**scene, **chosen, **given}

    def start_posture(self) -> np.ndarray:
        """The arm's joints at reset: :data:`~recat_rl.envs.robot.HOME`, or with
        ``layout_jitter`` the pointing-down posture whose grasp point is home's moved by an
        offset drawn uniformly from ``[-layout_jitter, layout_jitter]^3`` (reset seed)."""
        if self.layout_jitter == 0:
            return HOME
        offset = self.np_random.uniform(-self.layout_jitter, self.layout_jitter, 3)
        return self.arm.solve_ik(self.arm.grasp_point() + offset)

    def box(self, half, pos, rgba, mass=0.0) -> int:
        return add_box(self.client, half, pos, rgba, mass)

    def start_holding(self, body: int, rest: tuple[float, float, float]) -> None:
        """Start the episode gripping ``body`` (graspable) where it rests, its centre at
        ``rest``, as right after a pick's close: the arm is put with its grasp point there,
        fingers at :data:`HELD_WIDTH`, and ``body`` welded to the hand (for instructions with
        :data:`~recat_rl.envs.instructions.HELD`, read by
        :func:`~recat_rl.envs.instructions.starts_held`)."""
        self.arm.reset(self.arm.solve_ik(np.asarray(rest, dtype=np.float64)), HELD_WIDTH)
        self.arm.attach(body)

    def _advance(self) -> None:
        """One control period of physics, the arm tracking its commanded target (at reset: its
        start posture, so that the first observation shows the arm where it was put, not
        sagged under gravity while the objects settle)."""
        for _ in range(self.substeps):
            self.arm.track(1.0 / SIM_HZ)
            p.stepSimulation(physicsClientId=self.client)
        self.arm.sync()

    # -- gymnasium API -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if self.client is None:
            raise RuntimeError(f"reset: the {self.task} env is closed; make a new one")
        super().reset(seed=seed)
        options = dict(options or {})
        instruction = options.pop("instruction", None) or self.default_instruction
        self.parse_instruction(instruction)
        self.instruction = instruction
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(1.0 / SIM_HZ, physicsClientId=c)
        # the table top (z = 0) is the floor of the scene (no ground plane: its default checker
        # texture would z-fight with the table in the images)
        add_box(c, (0.6, 0.7, 0.005), (0.45, 0.0, -0.005), (0.55, 0.45, 0.35, 1.0))
        self.arm = Panda(c)
        self.home = self.start_posture()
        self.arm.reset(self.home, MAX_WIDTH)
        self.t = 0
        self._ended = False
        self.build_scene(options)
        if options:
            raise ValueError(f"options: unknown keys {sorted(options)} for task {self.task!r}")
        self._advance()  # the objects settle for one control period, the arm held at its start
        return self._observation(), self._info()

    def step(self, action):
        """One control step. Stepping a closed env, or before ``reset``, is a ``RuntimeError``;
        stepping after the episode ended (terminated or truncated) warns: call ``reset``."""
        if self.client is None:
            raise RuntimeError(f"step: the {self.task} env is closed; make a new one")
        if self.arm is None:
            raise RuntimeError(f"step: call reset() before step() on the {self.task} env")
        if self._ended:
            warnings.warn(
                f"step: the {self.task} episode has ended (terminated or truncated); "
                "call reset() before stepping again",
                RuntimeWarning,
                stacklevel=2,
            )
        self.arm.command(action)
        self._advance()
        self.arm.update_grasp()
        self.t += 1
        terminated = bool(self.update_stage())
        truncated = self.t >= self.max_steps and not terminated
        reward = 1.0 if (terminated and self.success) else 0.0
        self._ended = terminated or truncated
        return self._observation(), reward, terminated, truncated, self._info()

    def render(self) -> np.ndarray:
        """The side camera as ``[H, W, 3]`` uint8 (gymnasium's ``rgb_array``)."""
        if self.client is None:
            raise RuntimeError(f"render: the {self.task} env is closed; make a new one")
        return side_image(self.client, self.image_size).transpose(1, 2, 0)

    def close(self) -> None:
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None

    def _observation(self) -> dict[str, Any]:
        size = self.image_size
        if self.render_images:
            images = {
                "side": side_image(self.client, size),
                "wrist": wrist_image(self.client, self.arm, size),
            }
        else:
            images = {c: np.zeros((3, size, size), np.uint8) for c in CAMERAS}
        return {
            "observation": {"image": images, "proprio": self.arm.proprio()},
            "language_instruction": self.instruction,
        }

    def _info(self) -> dict[str, Any]:
        info = {k: self.stage_fields[k](v) for k, v in self.stage().items()}
        info["success"] = bool(self.success)
        return info
