"""Demonstrations on disk: one memmap folder per finished episode, a manifest, a merged buffer.

Layout of a dataset folder ``DIR``::

    DIR/manifest.json            task, env options, base seed, finished and failed attempts
    DIR/episodes/000007/         one episode: a ``LazyMemmapStorage`` dump (TED layout, [T])
    DIR/buffer/                  all episodes back to back (a ``LazyMemmapStorage`` dump)
    DIR/stats.json               normalization statistics of the merged buffer

Every step row holds the VLA keys ``("observation", "image", <camera>)``,
``("observation", "state")``, ``"language_instruction"``, ``"action"``, the ``"episode"``
index (int64), ``"is_init"``, ``"step_count"``, the task's stage fields, and ``("next", ...)``
with ``reward``, ``done``, ``terminated``, ``truncated``, ``success``, the stage fields and
``("next", "observation", "state")``. The next *images* are not stored (they are the next row's
images): :func:`load_demonstrations` rebuilds them on sampling with TorchRL's
``NextStateReconstructor`` (zeros at slice ends), like ``Collector(compact_obs=True)``.

Crash safety: an episode is written to ``episodes/.tmp-<index>`` and renamed into place
(atomic on POSIX), then the manifest is rewritten through a temporary file and
``os.replace``. A folder without its manifest entry (a crash between the two writes) is
adopted on the next run; leftover ``.tmp-*`` folders are deleted.

Examples:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> root = tempfile.mkdtemp()
    >>> ep = TensorDict({"action": torch.zeros(3, 8), "episode": torch.zeros(3, dtype=torch.long),
    ...                  ("next", "done"): torch.tensor([[False], [False], [True]])}, [3])
    >>> write_episode(root, 0, ep)
    >>> read_episode(root, 0)["action"].shape
    torch.Size([3, 8])
    >>> finished_episodes(root)
    [0]
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyMemmapStorage

MANIFEST = "manifest.json"
EPISODES = "episodes"
BUFFER = "buffer"


def episode_dir(root: str | os.PathLike, index: int) -> Path:
    return Path(root) / EPISODES / f"{index:06d}"


def _dump(td: TensorDictBase, folder: Path) -> None:
    storage = LazyMemmapStorage(td.shape[0], scratch_dir=folder)
    storage.set(torch.arange(td.shape[0]), td)
    storage.dumps(folder)


def load_storage(folder: str | os.PathLike) -> LazyMemmapStorage:
    """A ``LazyMemmapStorage`` mapped onto a dumped folder (no copy)."""
    folder = Path(folder)
    with open(folder / "storage_metadata.json") as f:
        length = json.load(f)["len"]
    storage = LazyMemmapStorage(length, scratch_dir=folder)
    storage.loads(folder)
    return storage


def write_episode(
    root: str | os.PathLike, index: int, td: TensorDictBase, meta: dict | None = None
) -> None:
    """Write one episode ``[T]`` (and ``meta``: file name -> JSON object) atomically."""
    if td.batch_dims != 1:
        raise ValueError(f"td: expected one episode with batch_size [T], got {list(td.shape)}")
    final = episode_dir(root, index)
    if final.exists():
        raise ValueError(f"index: episode {index} already exists at {final}")
    tmp = final.parent / f".tmp-{index:06d}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    _dump(td, tmp)
    for name, obj in (meta or {}).items():
        (tmp / name).write_text(json.dumps(obj))
    os.rename(tmp, final)


def read_episode(root: str | os.PathLike, index: int) -> TensorDictBase:
    """One stored episode ``[T]``."""
    storage = load_storage(episode_dir(root, index))
    return storage.get(torch.arange(len(storage)))


def finished_episodes(root: str | os.PathLike) -> list[int]:
    """Indices of the episodes whose folders were renamed into place (sorted)."""
    folder = Path(root) / EPISODES
    if not folder.exists():
        return []
    return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit())


def remove_partial(root: str | os.PathLike) -> list[str]:
    """Delete leftover ``.tmp-*`` episode folders of an interrupted run; return their names."""
    folder = Path(root) / EPISODES
    names = [p.name for p in folder.glob(".tmp-*")] if folder.exists() else []
    for name in names:
        shutil.rmtree(folder / name)
    return names


def read_manifest(root: str | os.PathLike) -> dict | None:
    path = Path(root) / MANIFEST
    if not path.exists():
        return None
    with open(path) as f:
        return json.load(f)


def write_manifest(root: str | os.PathLike, manifest: dict) -> None:
    """Rewrite the manifest atomically (temporary file + ``os.replace``)."""
    path = Path(root) / MANIFEST
    tmp = path.with_suffix(".json.tmp")
    with open(tmp, "w") as f:
        json.dump(manifest, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def merge_episodes(root: str | os.PathLike, indices: list[int]) -> Path:
    """Write the listed episodes back to back into ``DIR/buffer`` (atomically); return it."""
    if not indices:
        raise ValueError(f"indices: no finished episodes under {root}")
    lengths = [len(load_storage(episode_dir(root, i))) for i in indices]
    final = Path(root) / BUFFER
    tmp = Path(root) / f".tmp-{BUFFER}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    storage = LazyMemmapStorage(sum(lengths), scratch_dir=tmp)
    start = 0
    for index, length in zip(indices, lengths, strict=True):  # one episode in memory at a time
        storage.set(torch.arange(start, start + length), read_episode(root, index))
        start += length
    storage.dumps(tmp)
    with open(tmp / "episodes.json", "w") as f:
        json.dump(indices, f)
    old = Path(root) / f".old-{BUFFER}"
    if final.exists():
        os.rename(final, old)
    os.rename(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
    return final


def merged_storage(root: str | os.PathLike) -> LazyMemmapStorage:
    """The merged buffer's storage (memory-mapped), rebuilt first if the episodes changed."""
    buffer = Path(root) / BUFFER
    indices = finished_episodes(root)
    merged = None
    if (buffer / "episodes.json").exists():
        with open(buffer / "episodes.json") as f:
            merged = json.load(f)
    if merged != indices:
        merge_episodes(root, indices)
    return load_storage(buffer)
