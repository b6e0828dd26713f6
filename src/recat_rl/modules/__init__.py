"""TensorDict modules: the recurrent-module base and the memory cells, the memory stack, the
encoder, the policy, its configuration and persistence."""

from recat_rl.modules.action_queue import ChunkedActionQueue
from recat_rl.modules.configuration import (
    DecoderConfig,
    EncoderConfig,
    MemoryConfig,
    PolicyConfig,
)
from recat_rl.modules.encoder import ObservationEncoder
from recat_rl.modules.memory import RecurrentMemory
from recat_rl.modules.memory_cell import MemoryCell, make_memory_cell
from recat_rl.modules.policy import ChunkedPolicy, ReCATPolicy
from recat_rl.modules.recurrent import RecurrentModule, without_next_state
from recat_rl.nn.decoder.transformer import FlowMatchingDecoder

__all__ = [
    "ChunkedActionQueue",
    "ChunkedPolicy",
    "DecoderConfig",
    "EncoderConfig",
    "FlowMatchingDecoder",
    "MemoryCell",
    "MemoryConfig",
    "ObservationEncoder",
    "PolicyConfig",
    "ReCATPolicy",
    "RecurrentMemory",
    "RecurrentModule",
    "make_memory_cell",
    "without_next_state",
]
