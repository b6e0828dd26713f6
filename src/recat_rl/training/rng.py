"""Seeding, capturing and restoring every random stream a training step can draw from.

The streams are torch's global CPU generator (dropout, noise, flow-matching tau), the CUDA
generator of the current device when CUDA is initialized, numpy's and python's global
generators, and the batch ``torch.Generator`` the trainer hands to the batch function.
``rng_state`` returns them as tensors and plain python values only, so that the state loads
with ``torch.load(weights_only=True)``.

Examples:
    >>> import torch
    >>> gen = seed_all(3)
    >>> state = rng_state(gen)
    >>> a = torch.rand(2, generator=gen), torch.rand(2)
    >>> set_rng_state(state, gen)
    >>> b = torch.rand(2, generator=gen), torch.rand(2)
    >>> all(torch.equal(x, y) for x, y in zip(a, b))
    True
"""

from __future__ import annotations

import random

import numpy as np
import torch

_KEYS = ("torch", "numpy", "python", "generator")


def seed_all(seed: int) -> torch.Generator:
    """Seed torch, numpy and python with ``seed``; return a CPU batch generator seeded alike."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)
    return torch.Generator().manual_seed(seed)


def rng_state(generator: torch.Generator) -> dict:
    """All random states (see the module docstring) as a ``weights_only``-loadable dict."""
    np_state = np.random.get_state(legacy=False)
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "python": random.getstate(),
        "generator": generator.get_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict, generator: torch.Generator) -> None:
    """Restore what ``rng_state`` captured, in place (``generator`` included)."""
    missing = [k for k in _KEYS if k not in state]
    if missing:
        raise ValueError(f"state: missing random states {missing}, expected keys {list(_KEYS)}")
    torch.set_rng_state(state["torch"])
    np_state = state["numpy"]
    np.random.set_state(
        {
            "bit_generator": np_state["bit_generator"],
            "state": {"key": np_state["key"].numpy().astype(np.uint32), "pos": np_state["pos"]},
            "has_gauss": np_state["has_gauss"],
            "gauss": np_state["gauss"],
        }
    )
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    generator.set_state(state["generator"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])
