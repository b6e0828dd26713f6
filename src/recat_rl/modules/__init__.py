"""TensorDict modules: memory cells and the memory stack, the encoder, the decoder, the policy."""

from recat_rl.modules.encoder import EncoderConfig, ObservationEncoder
from recat_rl.modules.memory import RecurrentMemory
from recat_rl.modules.memory_cell import MemoryCell, make_memory_cell

__all__ = ["EncoderConfig", "MemoryCell", "ObservationEncoder", "RecurrentMemory", "make_memory_cell"]
