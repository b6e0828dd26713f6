"""Normalization statistics of actions and proprioception.

For each key (default ``"action"`` and ``("observation", "state")``) over all stored steps:
``mean``, ``std`` (population, floored at ``1e-6``), ``min``, ``max``, and the 1% / 99%
quantiles ``q01`` / ``q99``. :func:`normalize` maps ``x`` to ``(x - mean) / std``
(``mode="mean_std"``) or to ``[-1, 1]`` by ``2 (x - q01) / (q99 - q01) - 1``
(``mode="quantile"``, the range floored at ``1e-6``); :func:`unnormalize` inverts it.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> td = TensorDict({"action": torch.tensor([[0.0, 1.0], [2.0, 3.0]])}, [2])
    >>> stats = compute_stats(td, keys=["action"])
    >>> stats["action"]["mean"].tolist(), stats["action"]["std"].tolist()
    ([1.0, 2.0], [1.0, 1.0])
    >>> normalize(td["action"], stats["action"]).tolist()
    [[-1.0, -1.0], [1.0, 1.0]]
    >>> unnormalize(normalize(td["action"], stats["action"]), stats["action"]).tolist()
    [[0.0, 1.0], [2.0, 3.0]]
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
STAT_NAMES = ("mean", "std", "min", "max", "q01", "q99")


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


def _scale(stats: dict[str, torch.Tensor], mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    if mode == "mean_std":
        return stats["mean"], stats["std"]
    if mode == "quantile":
        half = ((stats["q99"] - stats["q01"]) / 2).clamp_min(1e-6)
        return stats["q01"] + half, half
    raise ValueError(f"mode: expected 'mean_std' or 'quantile', got {mode!r}")


def normalize(
    x: torch.Tensor, stats: dict[str, torch.Tensor], mode: str = "mean_std"
) -> torch.Tensor:
    """Normalize ``x [..., D]`` with one key's statistics (see the module docstring)."""
    centre, scale = _scale(stats, mode)
    if x.shape[-1] != centre.shape[-1]:
        raise ValueError(f"x: expected last dim {centre.shape[-1]}, got shape {tuple(x.shape)}")
    return (x - centre) / scale


def unnormalize(
    x: torch.Tensor, stats: dict[str, torch.Tensor], mode: str = "mean_std"
) -> torch.Tensor:
    """Invert :func:`normalize`."""
    centre, scale = _scale(stats, mode)
    if x.shape[-1] != centre.shape[-1]:
        raise ValueError(f"x: expected last dim {centre.shape[-1]}, got shape {tuple(x.shape)}")
    return x * scale + centre
