"""The two RGB cameras of the DROID-like setup (a fixed side camera and a wrist camera) and the
render camera of the videos.

All render with PyBullet's CPU TinyRenderer (``ER_TINY_RENDERER``, no shadows) to uint8
``[3, H, W]``. The side camera looks at the workspace from the robot's right; the wrist camera
rides on the hand, 6 cm in front of the palm, looking along the fingers. The render camera is
no policy input: a wider three-quarter view from the front right that shows the whole arm and
every object, for evaluation videos at a watchable size (its cost grows with the pixel count:
about 10 ms per 256 px frame on one CPU core, against under 1 ms for a 32 px policy image).

Examples:
    >>> import pybullet as p
    >>> from recat_rl.envs.robot import Panda
    >>> client = p.connect(p.DIRECT)
    >>> arm = Panda(client)
    >>> side_image(client, 32).shape, wrist_image(client, arm, 32).dtype
    ((3, 32, 32), dtype('uint8'))
    >>> render_image(client, 48).shape
    (3, 48, 48)
    >>> p.disconnect(client)
"""

from __future__ import annotations

import numpy as np
import pybullet as p

from recat_rl.envs.robot import HAND_LINK, Panda

CAMERAS = ("side", "wrist")
SIDE_EYE = (0.55, -0.7, 0.55)
SIDE_TARGET = (0.5, 0.0, 0.05)
RENDER_EYE = (1.3, -0.55, 0.85)
RENDER_TARGET = (0.42, 0.0, 0.15)


def _render(client: int, size: int, view: list[float], fov: float, near: float) -> np.ndarray:
    proj = p.computeProjectionMatrixFOV(fov, 1.0, near, 3.0, physicsClientId=client)
    _, _, rgba, _, _ = p.getCameraImage(
        size,
        size,
        view,
        proj,
        shadow=0,
        renderer=p.ER_TINY_RENDERER,
        physicsClientId=client,
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(size, size, 4)[..., :3]
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))


def side_image(client: int, size: int) -> np.ndarray:
    """The fixed side camera, uint8 ``[3, size, size]``."""
    view = p.computeViewMatrix(SIDE_EYE, SIDE_TARGET, (0, 0, 1), physicsClientId=client)
    return _render(client, size, view, fov=60.0, near=0.05)


def render_image(client: int, size: int) -> np.ndarray:
    """The render camera of the videos (module docstring), uint8 ``[3, size, size]``."""
    view = p.computeViewMatrix(RENDER_EYE, RENDER_TARGET, (0, 0, 1), physicsClientId=client)
    return _render(client, size, view, fov=55.0, near=0.05)


def wrist_image(client: int, arm: Panda, size: int) -> np.ndarray:
    """The wrist camera, uint8 ``[3, size, size]``."""
    pos, orn = arm.link_pose(HAND_LINK)
    rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    eye = np.asarray(pos) + rot @ np.array([0.06, 0.0, 0.0])
    target = eye + rot @ np.array([0.0, 0.0, 1.0])
    view = p.computeViewMatrix(eye, target, rot @ np.array([1.0, 0.0, 0.0]), physicsClientId=client)
    return _render(client, size, view, fov=75.0, near=0.01)
