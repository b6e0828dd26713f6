"""Checked reads of the observation keys every policy encoder takes: camera images and
proprioception of a ``[*B]`` tensordict, folded into ``prod(B)`` frames.

Bad input is a ``ValueError`` naming the key, what was expected and what came: a missing key,
a wrong shape, an image not uint8 (or float in ``[0, 1]``), a state not float or not finite.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> td = TensorDict({("observation", "image", "side"): torch.zeros(2, 5, 3, 8, 8,
    ...     dtype=torch.uint8), ("observation", "state"): torch.zeros(2, 5, 4)}, [2, 5])
    >>> camera_frames(td, ("observation", "image", "side"), 8, torch.float32).shape
    torch.Size([10, 3, 8, 8])
    >>> proprio_frames(td, ("observation", "state"), 3, torch.float32)
    Traceback (most recent call last):
    ...
    ValueError: ('observation', 'state'): expected proprioception of shape [*B=[2, 5], state_dim=3] float, got (2, 5, 4)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey


def camera_frames(
    td: TensorDictBase, key: NestedKey, size: int, dtype: torch.dtype
) -> torch.Tensor:
    """``td[key]`` ``[*B, 3, size, size]`` (uint8, or float in ``[0, 1]``) as ``dtype`` in
    ``[0, 1]``, shape ``[prod(B), 3, size, size]``."""
    bs = tuple(td.batch_size)
    expected = f"[*B={list(bs)}, 3, {size}, {size}] uint8, or float in [0, 1]"
    img = td.get(key, None)
    if img is None:
        raise ValueError(f"{key}: missing camera image; expected {expected}")
    if not isinstance(img, torch.Tensor) or tuple(img.shape) != (*bs, 3, size, size):
        shape = tuple(img.shape) if isinstance(img, torch.Tensor) else type(img)
        raise ValueError(f"{key}: expected a camera image of shape {expected}, got {shape}")
    if img.dtype == torch.uint8:
        img = img.to(dtype) / 255
    elif img.is_floating_point():
        lo, hi = torch.aminmax(img)
        if not (lo >= 0 and hi <= 1):
            raise ValueError(
                f"{key}: float images must lie in [0, 1] (got min {lo.item():.3g}, "
                f"max {hi.item():.3g}); expected {expected}"
            )
        img = img.to(dtype)
    else:
        raise ValueError(f"{key}: expected dtype uint8 or a float dtype, got {img.dtype}")
    return img.reshape(-1, 3, size, size)


def proprio_frames(
    td: TensorDictBase, key: NestedKey, state_dim: int, dtype: torch.dtype
) -> torch.Tensor:
    """``td[key]`` ``[*B, state_dim]`` (finite float) as ``dtype``, shape ``[prod(B), state_dim]``."""
    bs = tuple(td.batch_size)
    state = td.get(key, None)
    expected = f"[*B={list(bs)}, state_dim={state_dim}] float"
    if not isinstance(state, torch.Tensor) or tuple(state.shape) != (*bs, state_dim):
        got = tuple(state.shape) if isinstance(state, torch.Tensor) else state
        raise ValueError(f"{key}: expected proprioception of shape {expected}, got {got}")
    if not state.is_floating_point():
        raise ValueError(f"{key}: expected a float dtype, got {state.dtype}")
    if not bool(torch.isfinite(state).all()):
        raise ValueError(f"{key}: proprioception contains NaN or inf; expected finite {expected}")
    return state.reshape(-1, state_dim).to(dtype)
