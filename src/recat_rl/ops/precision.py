"""The one dtype rule of every update rule's kernels.

* The recurrent state -- and Mamba-3's cumulative angle -- is computed and returned in float32
  whatever the input dtype (bf16, fp16, float32), and in float64 when an input or the state is
  float64 (the exact references of the tests).
* Outputs come back in the dtype of the input they are read from (``x`` for the Mamba rules, ``q``
  for the delta rules).

Examples:
    >>> import torch
    >>> compute_dtype(torch.zeros(2, dtype=torch.bfloat16))
    torch.float32
    >>> compute_dtype(torch.zeros(2), torch.zeros(2, dtype=torch.float64))
    torch.float64
"""

from __future__ import annotations

import torch


def compute_dtype(*tensors: torch.Tensor) -> torch.dtype:
    """float64 if any of ``tensors`` is float64, else float32 (never lower)."""
    return torch.float64 if any(t.dtype == torch.float64 for t in tensors) else torch.float32
