"""Reading a collected dataset as a TorchRL replay buffer.

``load_demonstrations(DIR)`` returns a ``TensorDictReplayBuffer`` over the merged, memory-mapped
buffer of the dataset (see :mod:`recat_rl.data.episodes` for the layout), sampling with a
``SliceSampler`` on the ``"episode"`` key (``slice_len`` steps, or ``num_slices`` slices per
batch), and a ``NextStateReconstructor`` that rebuilds ``("next", "observation", "image", ...)``
from the following row of the slice (zeros at slice ends). Its ``stats`` attribute holds the
normalization statistics of :mod:`recat_rl.data.stats` (computed once, cached in
``DIR/stats.json``).

Examples:
    >>> load_demonstrations("/nonexistent")
    Traceback (most recent call last):
    ...
    ValueError: path: no finished episodes under /nonexistent
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from tensordict import TensorDict
from torchrl.data import SliceSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter
from torchrl.envs.transforms import NextStateReconstructor

from recat_rl.data.episodes import BUFFER, finished_episodes, merged_storage
from recat_rl.data.stats import compute_stats, load_stats, save_stats
from recat_rl.keys import ACTION, STATE

EPISODE_KEY = "episode"
CAMERAS = ("side", "wrist")


def dataset_stats(path: str | os.PathLike) -> dict:
    """Normalization statistics of a dataset folder (cached in ``stats.json``)."""
    path = Path(path)
    merged_storage(path)  # (re)builds DIR/buffer if the episodes changed
    indices = finished_episodes(path)
    cache = path / "stats.json"
    tag = path / "stats_episodes.json"
    if cache.exists() and tag.exists() and json.loads(tag.read_text()) == indices:
        return load_stats(cache)
    data = TensorDict.load_memmap(path / BUFFER).select(ACTION, STATE)  # memory-mapped
    stats = compute_stats(data)
    save_stats(stats, cache)
    tag.write_text(json.dumps(indices))
    return stats


def load_demonstrations(
    path: str | os.PathLike,
    *,
    batch_size: int | None = None,
    slice_len: int | None = None,
    num_slices: int | None = None,
    strict_length: bool = False,
) -> TensorDictReplayBuffer:
    """A read-only ``TensorDictReplayBuffer`` of a dataset folder (see the module docstring).

    With neither ``slice_len`` nor ``num_slices``, slices default to 32 steps.
    """
    path = Path(path)
    if not finished_episodes(path):
        raise ValueError(f"path: no finished episodes under {path}")
    if slice_len is None and num_slices is None:
        slice_len = 32
    storage = merged_storage(path)
    sampler = SliceSampler(
        slice_len=slice_len,
        num_slices=num_slices,
        traj_key=EPISODE_KEY,
        strict_length=strict_length,
    )
    images = [("observation", "image", c) for c in CAMERAS]
    buffer = TensorDictReplayBuffer(
        storage=storage,
        sampler=sampler,
        writer=ImmutableDatasetWriter(),
        batch_size=batch_size,
        transform=NextStateReconstructor(images, traj_key=EPISODE_KEY, fill_value=0),
    )
    buffer.stats = dataset_stats(path)
    return buffer
