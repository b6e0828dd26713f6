"""``torchrun``-compatible data parallelism: process group, DDP wrapping, rank-0 helpers.

``torchrun --nproc_per_node=G train.py`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``MASTER_ADDR`` and ``MASTER_PORT``; :func:`init_distributed` reads them and, when
``WORLD_SIZE > 1``, joins the process group (``gloo`` on CPU, ``nccl`` on CUDA, ``env://``
rendezvous). Without those variables everything runs as a single process (rank 0 of 1) and the
collectives below are no-ops. Multi-node runs need ``out_dir`` on a filesystem that every node
reads (only rank 0 writes; every rank reads the checkpoint it resumes from).

Examples:
    >>> info = DistInfo.from_env({})
    >>> info.rank, info.world_size, info.is_main, info.distributed
    (0, 1, True, False)
    >>> gather_objects({"a": 1}, info)
    [{'a': 1}]
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel


@dataclass(frozen=True)
class DistInfo:
    """This process's place in the job: ``rank`` of ``world_size``, ``local_rank`` on its node."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """Rank 0: the only process that writes files, logs and the progress bar."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> DistInfo:
        """Read ``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` (defaults 0 / 1 / 0)."""
        env = os.environ if env is None else env
        values = {}
        for name, default in (("RANK", 0), ("WORLD_SIZE", 1), ("LOCAL_RANK", 0)):
            text = env.get(name, str(default))
            if not text.isdigit():
                raise ValueError(f"{name}: expected a non-negative integer, got {text!r}")
            values[name] = int(text)
        if values["WORLD_SIZE"] < 1 or values["RANK"] >= values["WORLD_SIZE"]:
            raise ValueError(
                f"RANK: expected 0 <= RANK < WORLD_SIZE, got RANK={values['RANK']}, "
                f"WORLD_SIZE={values['WORLD_SIZE']}"
            )
        return cls(values["RANK"], values["WORLD_SIZE"], values["LOCAL_RANK"])


def init_distributed(device: torch.device) -> tuple[DistInfo, bool]:
    """Join the process group described by the environment; return ``(info, created)``.

    ``created`` is true when this call initialized the group (the caller then destroys it with
    :func:`shutdown`); a group initialized by the caller is reused and must match the env.
    """
    info = DistInfo.from_env()
    if not info.distributed:
        return info, False
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if dist.is_initialized():
        if dist.get_world_size() != info.world_size or dist.get_rank() != info.rank:
            raise ValueError(
                f"WORLD_SIZE/RANK: the environment says rank {info.rank} of "
                f"{info.world_size}, the process group rank {dist.get_rank()} of "
                f"{dist.get_world_size()}"
            )
        return info, False
    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend, rank=info.rank, world_size=info.world_size)
    return info, True


def wrap_ddp(module: nn.Module, device: torch.device) -> DistributedDataParallel:
    """``DistributedDataParallel`` around ``module`` (already on ``device``)."""
    device_ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(module, device_ids=device_ids)


def gather_objects(obj: object, info: DistInfo) -> list:
    """``obj`` of every rank, in rank order (a one-element list without a process group)."""
    if not info.distributed:
        return [obj]
    out = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def mean_over_ranks(value: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """The mean of ``value`` over all ranks (``value`` itself without a process group)."""
    if not info.distributed:
        return value
    total = value.detach().clone()
    dist.all_reduce(total)
    return total / info.world_size


def barrier(info: DistInfo) -> None:
    """Wait for every rank (no-op without a process group)."""
    if info.distributed:
        dist.barrier()


def shutdown(created: bool) -> None:
    """Destroy the process group if :func:`init_distributed` created it."""
    if created and dist.is_initialized():
        dist.destroy_process_group()
