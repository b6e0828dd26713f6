"""Scene assets: a light Franka Panda URDF and primitive-shape bodies.

The stock ``pybullet_data`` Panda carries ~10 MB of visual meshes, which makes PyBullet's CPU
TinyRenderer ~20 ms per 64x64 frame. :func:`light_panda_urdf` writes (once per process) a copy
whose visual meshes are the URDF's own collision meshes (a few thousand triangles), which renders
a 64x64 frame in ~1.6 ms. Links keep the URDF's kinematics, inertias and collision shapes.

Examples:
    >>> import os
    >>> os.path.exists(light_panda_urdf())
    True
"""

from __future__ import annotations

import functools
import os
import re
import tempfile

import pybullet as p
import pybullet_data

_PANDA_DIR = os.path.join(pybullet_data.getDataPath(), "franka_panda")
# Link colours of the light Panda (the collision meshes carry no material).
_WHITE = "0.92 0.92 0.92 1"
_GREY = "0.25 0.25 0.28 1"


@functools.lru_cache(maxsize=1)
def light_panda_urdf() -> str:
    """Path of a Panda URDF whose visuals are its collision meshes (written once per process)."""
    with open(os.path.join(_PANDA_DIR, "panda.urdf")) as f:
        text = f.read()
    collision = os.path.join(_PANDA_DIR, "meshes", "collision")
    text = re.sub(
        r"package://meshes/visual/(\w+)\.obj",
        lambda m: os.path.join(collision, m.group(1) + ".obj"),
        text,
    )
    text = text.replace("package://", _PANDA_DIR + "/")

    # Colour each visual (URDF material names are global, so each gets its own name): dark hand
    # and fingers, white arm links.
    count = iter(range(1000))

    def colour(match: re.Match) -> str:
        block = re.sub(r"<material[^>]*/>", "", match.group(0))
        block = re.sub(r"<material[^>]*>.*?</material>", "", block, flags=re.S)
        rgba = _GREY if ("hand" in block or "finger" in block) else _WHITE
        name = f"recat_{next(count)}"
        return block.replace(
            "</visual>", f'<material name="{name}"><color rgba="{rgba}"/></material></visual>'
        )

    text = re.sub(r"<visual>.*?</visual>", colour, text, flags=re.S)
    folder = tempfile.mkdtemp(prefix="recat_panda_")
    path = os.path.join(folder, "panda_light.urdf")
    with open(path, "w") as f:
        f.write(text)
    return path


def add_box(
    client: int,
    half_extents: tuple[float, float, float],
    position: tuple[float, float, float],
    rgba: tuple[float, float, float, float],
    mass: float = 0.0,
    yaw: float = 0.0,
) -> int:
    """A box body (static when ``mass == 0``); returns its body id."""
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=client)
    vis = p.createVisualShape(
        p.GEOM_BOX, halfExtents=half_extents, rgbaColor=rgba, physicsClientId=client
    )
    return p.createMultiBody(
        mass,
        col,
        vis,
        basePosition=position,
        baseOrientation=p.getQuaternionFromEuler((0.0, 0.0, yaw)),
        physicsClientId=client,
    )


def add_cylinder(
    client: int,
    radius: float,
    height: float,
    position: tuple[float, float, float],
    rgba: tuple[float, float, float, float],
    mass: float = 0.0,
) -> int:
    """An upright cylinder body (static when ``mass == 0``); returns its body id."""
    col = p.createCollisionShape(
        p.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=client
    )
    vis = p.createVisualShape(
        p.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=rgba, physicsClientId=client
    )
    return p.createMultiBody(mass, col, vis, basePosition=position, physicsClientId=client)
