"""Reading a collected dataset as a TorchRL replay buffer.

``load_demonstrations(DIR)`` returns a ``TensorDictReplayBuffer`` over the merged, memory-mapped
buffer of the dataset (see :mod:`recat_rl.data.episodes` for the layout), sampling with a
``SliceSampler`` on the ``"episode"`` key in one of two layouts:

* **slices** (``slice_len`` steps, or ``num_slices`` slices per batch): a flat ``[N]`` sample of
  consecutive slices, ``is_init`` set at every slice start, and a ``NextStateReconstructor`` that
  rebuilds ``("next", "observation", "image", ...)`` from the following row of the slice (zeros
  at slice ends);
* **whole episodes** (``episodes_per_batch=B``): a ``[B, T_max]`` sample (TorchRL's
  ``output_layout="batch_time"``) of ``B`` episodes drawn uniformly with replacement, each from
  its first step, ``T_max`` the dataset's longest episode; shorter ones are padded by repeating
  their last step and ``("collector", "mask") [B, T_max]`` is True on their real steps (the
  mask that TorchRL's losses and the policies' ``loss`` read). The next images are not rebuilt
  (``NextStateReconstructor`` takes flat samples only; imitation reads no next state).

Its ``stats`` attribute holds the normalization statistics of :mod:`recat_rl.data.stats`
(computed once, cached in ``DIR/stats.json``).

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

import torch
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
)
from recat_rl.data.stats import compute_stats, load_stats, save_stats
from recat_rl.files import write_json_atomic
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
    episodes_per_batch: int | None = None,
) -> TensorDictReplayBuffer:
    """A read-only ``TensorDictReplayBuffer`` of a dataset folder (see the module docstring).

    With neither ``slice_len``, ``num_slices`` nor ``episodes_per_batch``, slices default to 32
    steps. ``episodes_per_batch`` (whole episodes) excludes the three slice options.
    """
    path = Path(path)
    if not finished_episodes(path):
        raise ValueError(f"path: no finished episodes under {path}")
    storage = merged_storage(path)
    if episodes_per_batch is not None:
        given = {"batch_size": batch_size, "slice_len": slice_len, "num_slices": num_slices}
        given = [name for name, value in given.items() if value is not None]
        if given or strict_length:
            raise ValueError(
                f"episodes_per_batch: samples whole episodes, so {given or ['strict_length']} "
                "cannot be set with it"
            )
        if not isinstance(episodes_per_batch, int) or episodes_per_batch < 1:
            raise ValueError(
                f"episodes_per_batch: expected an int >= 1, got {episodes_per_batch!r}"
            )
        episode = storage[: len(storage)].get(EPISODE_KEY)
        longest = int(torch.unique_consecutive(episode, return_counts=True)[1].max())
        sampler = SliceSampler(
            num_slices=episodes_per_batch,
            traj_key=EPISODE_KEY,
            strict_length=False,
            output_layout="batch_time",
            cache_values=True,
        )
        batch_size, transform = episodes_per_batch * longest, None
    else:
        if slice_len is None and num_slices is None:
            slice_len = 32
        sampler = SliceSampler(
            slice_len=slice_len,
            num_slices=num_slices,
            traj_key=EPISODE_KEY,
            strict_length=strict_length,
            cache_values=True,
        )
        images = [("observation", "image", c) for c in CAMERAS]
        transform = NextStateReconstructor(images, traj_key=EPISODE_KEY, fill_value=0)
    buffer = TensorDictReplayBuffer(
        storage=storage,
        sampler=sampler,
        writer=ImmutableDatasetWriter(),
        batch_size=batch_size,
        transform=transform,
    )
    buffer.stats = dataset_stats(path)
    return buffer
