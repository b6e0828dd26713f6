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
HISTORY = ("recat", "history")  # short-history window (baselines/history.py)
HISTORY_FEATURES = (*HISTORY, "features")  # [*B, W, D] the window, oldest first
HISTORY_VALID = (*HISTORY, "valid")  # [*B, W] bool, False before the episode start
HISTORY_BUFFER = (*HISTORY, "buffer")  # state: ring buffer of past features [*B, L, D]
HISTORY_COUNT = (*HISTORY, "count")  # state: steps since the episode start [*B] long
RETRIEVAL = ("recat", "retrieval")  # gated retrieval memory (baselines/retrieval/memory.py)
RETRIEVAL_GATE = (*RETRIEVAL, "gate")  # [*B, 1] the gate g_t in {0, 1}
RETRIEVAL_STORE = (*RETRIEVAL, "store")  # state: FIFO of written features [*B, C, D]
RETRIEVAL_COUNT = (*RETRIEVAL, "count")  # state: steps since the episode start [*B] long


def image(camera: str) -> tuple[str, str, str]:
    """The key of one camera's image."""
    return (*IMAGE, camera)


def memory_state(layer: str, state: str) -> tuple[str, ...]:
    """The key of one recurrent state tensor of one memory layer."""
    return (*MEMORY, layer, state)
