"""Demonstration batches for imitation, read through TorchRL's replay buffer.

:class:`EpisodeBatches` draws ``[B, T]`` batches of whole episodes from a dataset folder of
``recat-rl collect``: the buffer of :func:`~recat_rl.data.dataset.load_demonstrations` with
``episodes_per_batch=B`` (the dataset's memory-mapped ``LazyMemmapStorage``, a ``SliceSampler``
on ``"episode"`` with ``output_layout="batch_time"``) samples ``B`` episodes uniformly with
replacement, padded to the dataset's longest; the batch is then cut to its own longest episode
``T``, so that ``("collector", "mask") [B, T]`` (True on real steps, the mask the policies'
``loss`` reads) has no all-padding column. The memory then runs over each episode as one causal
scan. Padded steps repeat the episode's last step; the loss never reads them.
"""

from __future__ import annotations

import os

import torch
from tensordict import TensorDictBase

from recat_rl import keys
from recat_rl.data.dataset import EPISODE_KEY, load_demonstrations

MASK = ("collector", "mask")


class EpisodeBatches:
    """``(step, generator) -> [B, T]`` batches of whole episodes from a dataset folder.

    ``generator`` alone draws the episodes (it is handed to the replay buffer with
    ``set_rng``), so that a resumed run draws the batches of an uninterrupted one.

    Examples:
        >>> EpisodeBatches("/nonexistent", batch_size=2)
        Traceback (most recent call last):
        ...
        ValueError: path: no finished episodes under /nonexistent
    """

    def __init__(self, path: str | os.PathLike, batch_size: int) -> None:
        self.buffer = load_demonstrations(path, episodes_per_batch=batch_size)
        self.batch_size = batch_size
        self._first = self.buffer.storage[0]
        episode = self.buffer.storage[: len(self.buffer.storage)].get(EPISODE_KEY)
        self._episodes = len(torch.unique_consecutive(episode))

    def __len__(self) -> int:
        """The number of episodes in the dataset."""
        return self._episodes

    @property
    def action_dim(self) -> int:
        return self._first.get(keys.ACTION).shape[-1]

    @property
    def state_dim(self) -> int:
        return self._first.get(keys.STATE).shape[-1]

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names, in the dataset's order (none for state observations)."""
        images = self._first.get(keys.IMAGE, None)
        return () if images is None else tuple(images.keys())

    def __call__(self, step: int, generator: torch.Generator) -> TensorDictBase:
        self.buffer.set_rng(generator)
        batch = self.buffer.sample()
        return batch[:, : int(batch.get(MASK).sum(1).max())]
