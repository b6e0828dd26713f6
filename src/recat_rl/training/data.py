"""Demonstration batches for imitation: :class:`EpisodeBatches` draws ``[B, T]`` batches of
whole episodes (padded to the longest, with a ``"mask"`` of valid steps) from a dataset folder
of ``recat-rl collect``; the memory then runs over each episode as one causal scan."""

from __future__ import annotations

import os

import torch
from tensordict import NonTensorStack, TensorDictBase, pad_sequence

from recat_rl import keys
from recat_rl.data.dataset import EPISODE_KEY
from recat_rl.data.episodes import merged_storage


class EpisodeBatches:
    """``(step, generator) -> [B, T_max]`` batches of whole episodes from a dataset folder.

    Episodes are padded at the end to the longest one drawn; ``"mask"`` is True on real steps.
    """

    def __init__(self, path: str | os.PathLike, batch_size: int) -> None:
        storage = merged_storage(path)
        data = storage[: len(storage)]
        episode = data.get(EPISODE_KEY)
        if episode.numel() == 0:
            raise ValueError(f"path: the dataset {path} holds no steps")
        bounds = torch.nonzero(torch.diff(episode, prepend=episode[:1] - 1)).flatten().tolist()
        self.spans = list(zip(bounds, [*bounds[1:], episode.numel()], strict=True))
        self.data, self.batch_size = data, batch_size

    def __len__(self) -> int:
        return len(self.spans)

    @property
    def action_dim(self) -> int:
        return self.data.get(keys.ACTION).shape[-1]

    @property
    def state_dim(self) -> int:
        return self.data.get(keys.STATE).shape[-1]

    @property
    def cameras(self) -> tuple[str, ...]:
        """Camera names, in the dataset's order (none for state observations)."""
        images = self.data.get(keys.IMAGE, None)
        return () if images is None else tuple(images.keys())

    def __call__(self, step: int, generator: torch.Generator) -> TensorDictBase:
        picks = torch.randint(len(self.spans), (self.batch_size,), generator=generator).tolist()
        episodes = [self.data[slice(*self.spans[i])] for i in picks]
        texts = [ep[0].get(keys.INSTRUCTION) for ep in episodes]
        tensors = [ep.exclude(keys.INSTRUCTION, "next").to_tensordict() for ep in episodes]
        batch = pad_sequence(tensors, pad_dim=0, return_mask=True)
        mask = batch.pop("masks")
        batch["mask"] = mask.get(keys.ACTION).reshape(batch.shape)
        T = batch.shape[1]
        batch[keys.INSTRUCTION] = NonTensorStack.from_list([[t] * T for t in texts])
        return batch
