"""Every TensorDict key that ReCAT defines, in one place.

Keys named by TorchRL's VLA schema (``torchrl.data.vla.schema``) are re-exported here so that
modules use one spelling. ReCAT's own keys live under ``"recat"``.

Examples:
    >>> from recat_rl import keys
    >>> keys.Z, keys.M
    (('recat', 'z'), ('recat', 'm'))
    >>> keys.memory_state("block3", "ssm")
    ('recat', 'memory', 'block3', 'ssm')
"""

from __future__ import annotations

IMAGE = ("observation", "image")  # + (<camera>,): uint8 [*B, 3, H, W]
STATE = ("observation", "state")  # proprioception [*B, d_p]
INSTRUCTION = "language_instruction"  # NonTensorData text
ACTION = "action"
ACTION_CHUNK = ("vla_action", "chunk")  # [*B, K, d_a]
ACTION_IS_PAD = "action_is_pad"
IS_INIT = "is_init"

Z = ("recat", "z")  # frame feature
M = ("recat", "m")  # memory readout
MEMORY = ("recat", "memory")  # + (<layer>, <state>)
QUEUE = ("recat", "queue")  # + (<field>,)


def image(camera: str) -> tuple[str, str, str]:
    """The key of one camera's image."""
    return (*IMAGE, camera)


def memory_state(layer: str, state: str) -> tuple[str, ...]:
    """The key of one recurrent state tensor of one memory layer."""
    return (*MEMORY, layer, state)
