"""Kernels: pure functions on tensors, one update rule per module (chunked scan + single step)."""
