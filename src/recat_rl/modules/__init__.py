"""TensorDict modules: memory cells and the memory stack, the encoder, the decoder, the policy."""

from recat_rl.modules.action_queue import ChunkedActionQueue
from recat_rl.modules.configuration import EncoderConfig
from recat_rl.modules.encoder import ObservationEncoder
from recat_rl.modules.memory import RecurrentMemory
from recat_rl.modules.memory_cell import MemoryCell, make_memory_cell
from recat_rl.modules.policy import ReCATPolicy
from recat_rl.nn.decoder.transformer import FlowMatchingDecoder

__all__ = [
    "ChunkedActionQueue",
    "EncoderConfig",
    "FlowMatchingDecoder",
    "MemoryCell",
    "ObservationEncoder",
    "ReCATPolicy",
    "RecurrentMemory",
    "make_memory_cell",
]
