"""The Franka Panda: joint-space position control, proprioception, IK and a constraint grasp.

Action contract (8-d, absolute): ``a[:7]`` joint position targets (rad), ``a[7]`` gripper width
(m, distance between the fingers). Targets outside :data:`ACTION_LOW` / :data:`ACTION_HIGH`
(the URDF joint limits, width ``[0, 0.08]``) are clipped; non-finite actions raise.

Proprioception (8-d): the 7 measured joint positions and the measured gripper width.

Grasping is a fixed constraint (a documented simplification that makes the scripted experts
reliable): when the commanded width is below an object's grasp width and the object's centre is
within :data:`GRASP_RADIUS` of the grasp point between the fingertips, the object is centred at
the grasp point, aligned with the hand (upright when the hand points down) and welded there;
opening the gripper beyond that width releases it from exactly that pose, at rest. The arm does
not collide with task objects, and a held object does not collide with the other graspable
objects (objects collide with the table, the static fixtures and each other). The joints are
ideally position-controlled (see :meth:`Panda.track`).

Examples:
    >>> import pybullet as p
    >>> client = p.connect(p.DIRECT)
    >>> arm = Panda(client)
    >>> arm.proprio().shape
    (8,)
    >>> p.disconnect(client)
"""

from __future__ import annotations

import numpy as np
import pybullet as p

from recat_rl.envs._assets import light_panda_urdf

ARM_JOINTS = (0, 1, 2, 3, 4, 5, 6)
FINGER_JOINTS = (9, 10)
HAND_LINK = 8
GRASP_LINK = 11  # panda_grasptarget: between the fingertips
MAX_WIDTH = 0.08
GRASP_RADIUS = 0.025
ARM_LOW = np.array([-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671])
ARM_HIGH = np.array([2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671])
ACTION_LOW = np.append(ARM_LOW, 0.0).astype(np.float32)
ACTION_HIGH = np.append(ARM_HIGH, MAX_WIDTH).astype(np.float32)
HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
VELOCITY_LIMIT = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])  # rad/s (URDF)
FINGER_SPEED = 0.2  # m/s per finger (URDF)
DOWN = p.getQuaternionFromEuler((np.pi, 0.0, 0.0))


def clip_action(action: np.ndarray) -> np.ndarray:
    """Clip an 8-d action to the joint and width limits; raise on a wrong shape or non-finite."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (8,):
        raise ValueError(f"action: expected shape (8,) (7 joint targets + width), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"action: expected finite values, got {a.tolist()}")
    return np.clip(a, ACTION_LOW, ACTION_HIGH)


class Panda:
    """One Panda arm in a PyBullet client, fixed at the origin."""

    def __init__(self, client: int) -> None:
        self.client = client
        self.body = p.loadURDF(light_panda_urdf(), useFixedBase=True, physicsClientId=client)
        self.held: int | None = None
        self._constraint: int | None = None
        self._grasp_widths: dict[int, float] = {}
        self.reset(HOME, MAX_WIDTH)
        hand_pos, hand_orn = self.link_pose(HAND_LINK)
        inv_pos, inv_orn = p.invertTransform(hand_pos, hand_orn)
        self._grasp_offset = p.multiplyTransforms(
            inv_pos, inv_orn, tuple(self.grasp_point()), (0, 0, 0, 1)
        )[0]

    # -- state -------------------------------------------------------------------------------
    def reset(self, q: np.ndarray, width: float) -> None:
        """Teleport to joint positions ``q`` and gripper ``width``; release any held object."""
        self.release()
        self._q = np.asarray(q, dtype=np.float64).copy()
        self._half = float(width) / 2
        self._velocity = [0.0] * 9
        self.sync()
        for j in ARM_JOINTS + FINGER_JOINTS:  # no motors: joints are set by track()
            p.setJointMotorControl2(
                self.body, j, p.VELOCITY_CONTROL, force=0.0, physicsClientId=self.client
            )
        self.command(np.append(q, width))

    def joints(self) -> np.ndarray:
        states = p.getJointStates(self.body, ARM_JOINTS, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def width(self) -> float:
        states = p.getJointStates(self.body, FINGER_JOINTS, physicsClientId=self.client)
        return float(states[0][0] + states[1][0])

    def proprio(self) -> np.ndarray:
        return np.append(self.joints(), self.width()).astype(np.float32)

    def grasp_point(self) -> np.ndarray:
        return np.asarray(self.link_pose(GRASP_LINK)[0])

    def link_pose(self, link: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
        state = p.getLinkState(
            self.body, link, computeForwardKinematics=1, physicsClientId=self.client
        )
        return state[4], state[5]

    # -- control -----------------------------------------------------------------------------
    def command(self, action: np.ndarray) -> None:
        """Set the (clipped) 8-d target that :meth:`track` moves towards."""
        self.commanded = clip_action(action)

    def track(self, dt: float) -> None:
        """Move every joint towards its target by at most ``velocity_limit * dt`` (one physics step).

        The arm is ideally position-controlled: the joint positions are integrated here (not
        read back from the physics, so gravity never makes them sag) and set kinematically with
        the matching velocity, so that held objects follow; the fingers move at
        :data:`FINGER_SPEED`. Call :meth:`sync` after the physics steps of a control period.
        """
        step = np.clip(self.commanded[:7] - self._q, -VELOCITY_LIMIT * dt, VELOCITY_LIMIT * dt)
        half = self.commanded[7] / 2 - self._half
        dhalf = float(np.clip(half, -FINGER_SPEED * dt, FINGER_SPEED * dt))
        self._q = self._q + step
        self._half = self._half + dhalf
        self._velocity = [*(step / dt).tolist(), dhalf / dt, dhalf / dt]
        self.sync()
        # velocity motors keep the set velocity through the physics step
        p.setJointMotorControlArray(
            self.body,
            ARM_JOINTS + FINGER_JOINTS,
            p.VELOCITY_CONTROL,
            targetVelocities=self._velocity,
            forces=[1000.0] * 9,
            physicsClientId=self.client,
        )

    def sync(self) -> None:
        """Set the joints to the integrated positions (undoing any drift of a physics step).

        A held object is set to its held pose, at rest: it moves rigidly with the hand, so that
        what the cameras see is a function of the joints and the free objects only.
        """
        positions = [*self._q.tolist(), self._half, self._half]
        for j, v, dv in zip(ARM_JOINTS + FINGER_JOINTS, positions, self._velocity, strict=True):
            p.resetJointState(self.body, j, v, dv, physicsClientId=self.client)
        if self.held is not None:
            pos, orn = self._held_pose()
            c = self.client
            p.resetBasePositionAndOrientation(self.held, pos, orn, physicsClientId=c)
            p.resetBaseVelocity(self.held, (0, 0, 0), (0, 0, 0), physicsClientId=c)

    # -- grasping ----------------------------------------------------------------------------
    def make_graspable(self, body: int, grasp_width: float) -> None:
        """Let ``body`` be grasped when the commanded width is below ``grasp_width``."""
        self._grasp_widths[body] = grasp_width
        for link in range(-1, p.getNumJoints(self.body, physicsClientId=self.client)):
            p.setCollisionFilterPair(self.body, body, link, -1, 0, physicsClientId=self.client)

    def _collide_with_objects(self, body: int, enable: bool) -> None:
        for other in self._grasp_widths:
            if other != body:
                p.setCollisionFilterPair(
                    body, other, -1, -1, int(enable), physicsClientId=self.client
                )

    def _held_pose(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Where a held object sits: centred at the grasp point, upright when the hand is down."""
        hand_pos, hand_orn = self.link_pose(HAND_LINK)
        return p.multiplyTransforms(hand_pos, hand_orn, self._grasp_offset, DOWN)

    def attach(self, body: int) -> None:
        """Weld ``body`` to the hand, centred between the fingertips and aligned with the hand."""
        self.release()
        pos, orn = self._held_pose()
        p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=self.client)
        self._constraint = p.createConstraint(
            self.body,
            HAND_LINK,
            body,
            -1,
            p.JOINT_FIXED,
            (0, 0, 0),
            self._grasp_offset,
            (0, 0, 0),
            parentFrameOrientation=DOWN,
            physicsClientId=self.client,
        )
        p.changeConstraint(self._constraint, maxForce=500.0, physicsClientId=self.client)
        self.held = body
        self._collide_with_objects(body, False)

    def release(self) -> None:
        """Drop the held object from its exact held pose, at rest (no constraint lag or jitter)."""
        if self._constraint is not None:
            p.removeConstraint(self._constraint, physicsClientId=self.client)
            pos, orn = self._held_pose()
            c = self.client
            p.resetBasePositionAndOrientation(self.held, pos, orn, physicsClientId=c)
            p.resetBaseVelocity(self.held, (0, 0, 0), (0, 0, 0), physicsClientId=c)
            self._collide_with_objects(self.held, True)
        self._constraint = None
        self.held = None

    def update_grasp(self) -> None:
        """Apply the grasp rule after a control step (see the module docstring)."""
        width = float(self.commanded[7])
        if self.held is not None:
            if width > self._grasp_widths[self.held]:
                self.release()
            return
        tip = self.grasp_point()
        for body, grasp_width in self._grasp_widths.items():
            if width >= grasp_width:
                continue
            pos = np.array(p.getBasePositionAndOrientation(body, physicsClientId=self.client)[0])
            if np.linalg.norm(pos - tip) < GRASP_RADIUS:
                self.attach(body)
                return

    # -- inverse kinematics ------------------------------------------------------------------
    def solve_ik(
        self, position: np.ndarray, yaw: float = 0.0, rest: np.ndarray | None = None
    ) -> np.ndarray:
        """Joint positions that put the grasp point at ``position`` pointing down with ``yaw``.

        Deterministic: the solve starts from ``rest`` (default :data:`HOME`), and the arm's
        current joint state is restored afterwards.
        """
        rest = HOME if rest is None else rest
        saved = [
            s[:2]
            for s in p.getJointStates(
                self.body, ARM_JOINTS + FINGER_JOINTS, physicsClientId=self.client
            )
        ]
        orn = p.getQuaternionFromEuler((np.pi, 0.0, yaw))
        for j, v in zip(ARM_JOINTS, rest, strict=True):
            p.resetJointState(self.body, j, float(v), physicsClientId=self.client)
        q = np.asarray(rest, dtype=float)
        for _ in range(4):
            sol = p.calculateInverseKinematics(
                self.body,
                GRASP_LINK,
                position.tolist(),
                orn,
                lowerLimits=[*ARM_LOW.tolist(), 0.0, 0.0],
                upperLimits=[*ARM_HIGH.tolist(), 0.04, 0.04],
                jointRanges=[*(ARM_HIGH - ARM_LOW).tolist(), 0.04, 0.04],
                restPoses=[*list(rest), 0.02, 0.02],
                maxNumIterations=200,
                residualThreshold=1e-6,
                physicsClientId=self.client,
            )
            q = np.clip(np.array(sol[:7]), ARM_LOW, ARM_HIGH)
            for j, v in zip(ARM_JOINTS, q, strict=True):
                p.resetJointState(self.body, j, float(v), physicsClientId=self.client)
        for j, (pos, vel) in zip(ARM_JOINTS + FINGER_JOINTS, saved, strict=True):
            p.resetJointState(self.body, j, pos, vel, physicsClientId=self.client)
        return q
