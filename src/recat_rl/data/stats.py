"""Normalization statistics of actions and proprioception.

For each key (default ``"action"`` and ``("observation", "state")``) over all stored steps:
``mean``, ``std`` (population, floored at ``1e-6``), ``min``, ``max``, and the 1% / 99%
quantiles ``q01`` / ``q99``: the statistics that the policies' normalizer
(:class:`recat_rl.nn.normalizer.ActionNormalizer`, stored with the weights) takes.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from recat_rl.nn.normalizer import ActionNormalizer
    >>> td = TensorDict({"action": torch.tensor([[0.0, 1.0], [2.0, 3.0]])}, [2])
    >>> stats = compute_stats(td, keys=["action"])
    >>> stats["action"]["mean"].tolist(), stats["action"]["std"].tolist()
    ([1.0, 2.0], [1.0, 1.0])
    >>> ActionNormalizer.from_stats(stats["action"]).normalize(td["action"]).tolist()
    [[-1.0, -1.0], [1.0, 1.0]]
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from recat_rl.files import write_json_atomic
from recat_rl.keys import ACTION, STATE

DEFAULT_KEYS: tuple[NestedKey, ...] = (ACTION, STATE)


def _name(key: NestedKey) -> str:
    return key if isinstance(key, str) else ".".join(key)


def compute_stats(
    data: TensorDictBase, keys: Sequence[NestedKey] = DEFAULT_KEYS
) -> dict[str, dict[str, torch.Tensor]]:
    """Per-dimension statistics of each key over the leading (step) dimension of ``data``."""
    out: dict[str, dict[str, torch.Tensor]] = {}
    for key in keys:
        x = data.get(key).reshape(data.shape[0], -1).double()
        q = torch.quantile(x, torch.tensor([0.01, 0.99], dtype=x.dtype), dim=0)
        out[_name(key)] = {
            "mean": x.mean(0).float(),
            "std": x.std(0, correction=0).clamp_min(1e-6).float(),
            "min": x.min(0).values.float(),
            "max": x.max(0).values.float(),
            "q01": q[0].float(),
            "q99": q[1].float(),
        }
    return out


def save_stats(stats: dict[str, dict[str, torch.Tensor]], path: str | os.PathLike) -> None:
    """Write statistics as JSON lists (atomically), readable by :func:`load_stats`."""
    write_json_atomic(path, {k: {s: v.tolist() for s, v in d.items()} for k, d in stats.items()})


def load_stats(path: str | os.PathLike) -> dict[str, dict[str, torch.Tensor]]:
    """Statistics saved by :func:`save_stats` (a dataset's ``stats.json``)."""
    with open(path) as f:
        raw = json.load(f)
    return {k: {s: torch.tensor(v) for s, v in d.items()} for k, d in raw.items()}
