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

import hashlib
import json
import os
from pathlib import Path

from torchrl.data import SliceSampler, TensorDictReplayBuffer
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter
from torchrl.envs.transforms import NextStateReconstructor

from recat_rl.data.episodes import (
    BUFFER,
    MANIFEST,
    dataset_lock,
    finished_episodes,
    merged_storage,
    read_manifest,
    write_json_atomic,
)
from recat_rl.data.stats import compute_stats, load_stats, save_stats
from recat_rl.keys import ACTION, STATE

EPISODE_KEY = "episode"
CAMERAS = ("side", "wrist")


def dataset_identity(path: str | os.PathLike) -> dict:
    """What a training run records of its dataset: ``{"task", "manifest_sha256", "episodes"}``
    (the hash of ``manifest.json``'s canonical JSON: task, env options, seed and every episode).

    Examples:
        >>> dataset_identity("/nonexistent")
        Traceback (most recent call last):
        ...
        FileNotFoundError: data: /nonexistent has no manifest.json (not a folder of recat-rl collect)
    """
    manifest = read_manifest(path)
    if manifest is None:
        raise FileNotFoundError(
            f"data: {path} has no {MANIFEST} (not a folder of recat-rl collect)"
        )
    canonical = json.dumps(manifest, sort_keys=True, separators=(",", ":"))
    return {
        "task": manifest.get("task"),
        "manifest_sha256": hashlib.sha256(canonical.encode()).hexdigest(),
        "episodes": len(manifest["episodes"]),
    }


def dataset_stats(path: str | os.PathLike) -> dict:
    """Normalization statistics of a dataset folder (cached in ``stats.json``, written
    atomically under the dataset lock, for the episodes listed in ``stats_episodes.json``)."""
    path = Path(path)
    cache, tag = path / "stats.json", path / "stats_episodes.json"
    merged_storage(path)  # refuses an empty or damaged folder before any lock file is made
    with dataset_lock(path):  # re-entrant: merged_storage takes it too
        storage = merged_storage(path)  # (re)built if the episodes changed meanwhile
        indices = json.loads((path / BUFFER / "episodes.json").read_text())
        if cache.exists() and tag.exists() and json.loads(tag.read_text()) == indices:
            return load_stats(cache)
        data = storage[: len(storage)].select(ACTION, STATE)  # memory-mapped
        stats = compute_stats(data)
        save_stats(stats, cache)
        write_json_atomic(tag, indices)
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
