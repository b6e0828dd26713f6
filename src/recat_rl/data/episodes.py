"""Demonstrations on disk: one memmap folder per finished episode, a manifest, a merged buffer.

Layout of a dataset folder ``DIR``::

    DIR/manifest.json            task, env options, base seed, finished and failed attempts
    DIR/episodes/000007/         one episode: a ``LazyMemmapStorage`` dump (TED layout, [T])
    DIR/buffer/                  all episodes back to back (a ``LazyMemmapStorage`` dump)
    DIR/stats.json               normalization statistics of the merged buffer
    DIR/.lock                    the dataset lock (``filelock``): appends and buffer rebuilds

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

Concurrency: appends (episode + manifest) and rebuilds of ``DIR/buffer`` hold the dataset lock
(:func:`dataset_lock`), so a reader never sees a half-built buffer; a rebuild is written into
a fresh ``.tmp-buffer-*`` folder and swapped in by renames under the lock.

Integrity: before a memmap folder is mapped, :func:`check_storage` compares the size of every
``.memmap`` file with the shape and dtype in its ``meta.json`` (and the row count in
``storage_metadata.json``); a missing, truncated or unreadable file raises
:class:`DamagedDataError` naming it. A damaged episode is never read (torch would read the
missing rows as zeros and extend the file back to its full size); ``recat-rl collect
--repair`` re-collects it from its recorded seed. A damaged merged buffer is rebuilt.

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
    >>> with open(episode_dir(root, 0) / "action.memmap", "r+b") as f:
    ...     _ = f.truncate(40)
    >>> read_episode(root, 0)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    recat_rl.data.episodes.DamagedDataError: .../000000/action.memmap: 40 bytes, expected 96 (shape [3, 8], torch.float32)...
"""

from __future__ import annotations

import errno
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import torch
from filelock import FileLock
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from torchrl.data import LazyMemmapStorage

from recat_rl.files import write_json_atomic

MANIFEST = "manifest.json"
EPISODES = "episodes"
BUFFER = "buffer"
LOCK = ".lock"
STORAGE_META = "storage_metadata.json"
REPAIR_HINT = "rerun `recat-rl collect` on this folder with its options and --repair"


class DamagedDataError(ValueError):
    """A stored episode or buffer is missing a file, truncated or unreadable; names the file."""


def episode_dir(root: str | os.PathLike, index: int) -> Path:
    """``root/episodes/<index, 6 digits>``."""
    return Path(root) / EPISODES / f"{index:06d}"


def dataset_lock(root: str | os.PathLike, name: str = LOCK) -> FileLock:
    """An inter-process lock file of a dataset folder: ``root/.lock`` (held by appends and
    merged-buffer rebuilds; re-entrant within a process) or another ``name``.
    ``with lock:`` waits for it; ``with lock.acquire(timeout=0):`` fails at once if held."""
    return FileLock(Path(root).resolve() / name, is_singleton=True)


def _read_json(path: Path) -> object:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise DamagedDataError(f"{path}: missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DamagedDataError(f"{path}: not valid JSON ({err})") from err


def _check_tensordict_folder(folder: Path, rows: int) -> None:
    meta = _read_json(folder / "meta.json")
    if not isinstance(meta, dict):
        raise DamagedDataError(f"{folder / 'meta.json'}: expected a JSON object")
    for key, entry in meta.items():
        if not isinstance(entry, dict):
            continue
        if entry.get("type") == "TensorDict":
            _check_tensordict_folder(folder / key, rows)
            continue
        if entry.get("type") == "NonTensorStack":  # the strings are in its own meta.json
            data = _read_json(folder / key / "meta.json")
            if not isinstance(data, dict) or len(data.get("data", ())) != rows:
                raise DamagedDataError(f"{folder / key / 'meta.json'}: expected {rows} entries")
            continue
        if "shape" not in entry or "dtype" not in entry or entry.get("is_nested"):
            continue
        shape, path = entry["shape"], folder / f"{key}.memmap"
        dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."), None)
        if not isinstance(dtype, torch.dtype) or not shape or shape[0] != rows:
            raise DamagedDataError(
                f"{folder / 'meta.json'}: entry {key!r} has shape {shape} and dtype "
                f"{entry['dtype']}; expected {rows} rows of a torch dtype"
            )
        expected = math.prod(shape) * dtype.itemsize
        size = path.stat().st_size if path.is_file() else None
        if size != expected:
            found = "missing" if size is None else f"{size} bytes"
            raise DamagedDataError(f"{path}: {found}, expected {expected} (shape {shape}, {dtype})")


def check_storage(folder: str | os.PathLike) -> int:
    """Check a dumped ``LazyMemmapStorage`` folder without mapping it; return its row count.

    Raises :class:`DamagedDataError` naming the first missing, truncated or unreadable file.
    """
    folder = Path(folder)
    meta = _read_json(folder / STORAGE_META)
    rows = meta.get("len") if isinstance(meta, dict) else None
    if not isinstance(rows, int) or rows < 1:
        raise DamagedDataError(f"{folder / STORAGE_META}: expected a positive 'len', got {meta}")
    _check_tensordict_folder(folder, rows)
    return rows


def require_free_space(folder: str | os.PathLike, needed: int, what: str) -> None:
    """Raise ``OSError(ENOSPC)`` unless ``folder``'s file system has ``needed`` bytes free:
    memory-mapped writes on a full disk kill the process with SIGBUS instead of raising."""
    free = shutil.disk_usage(folder).free
    if free < needed:
        raise OSError(
            errno.ENOSPC,
            f"{folder} has {free / 2**20:.1f} MiB free, {what} needs about "
            f"{needed / 2**20:.1f} MiB; free some space and rerun the same command (it resumes)",
        )


def _dump(td: TensorDictBase, folder: Path) -> None:
    storage = LazyMemmapStorage(td.shape[0], scratch_dir=folder)
    storage.set(torch.arange(td.shape[0]), td)
    storage.dumps(folder)


def load_storage(folder: str | os.PathLike) -> LazyMemmapStorage:
    """A ``LazyMemmapStorage`` mapped onto a dumped folder (no copy), checked first
    (:func:`check_storage`)."""
    folder = Path(folder)
    storage = LazyMemmapStorage(check_storage(folder), scratch_dir=folder)
    storage.loads(folder)
    return storage


def write_episode(
    root: str | os.PathLike, index: int, td: TensorDictBase, meta: dict | None = None
) -> None:
    """Write one episode ``[T]`` (and ``meta``: file name -> JSON object) atomically."""
    if td.batch_dims != 1 or td.shape[0] < 1:
        raise ValueError(f"td: expected one episode with batch_size [T >= 1], got {list(td.shape)}")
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


def remove_episode(root: str | os.PathLike, index: int) -> None:
    """Delete a stored episode (renamed out of the finished set first, then removed)."""
    final = episode_dir(root, index)
    doomed = final.parent / f".tmp-removed-{index:06d}"
    os.rename(final, doomed)
    shutil.rmtree(doomed)


def read_episode(root: str | os.PathLike, index: int) -> TensorDictBase:
    """One stored episode ``[T]`` (:class:`DamagedDataError` if it is damaged)."""
    storage = load_storage(episode_dir(root, index))
    return storage.get(torch.arange(len(storage)))


def finished_episodes(root: str | os.PathLike) -> list[int]:
    """Indices of the episodes whose folders were renamed into place (sorted)."""
    folder = Path(root) / EPISODES
    if not folder.exists():
        return []
    return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit())


def damaged_episodes(root: str | os.PathLike) -> dict[int, str]:
    """``{index: what is wrong}`` for every finished episode that fails :func:`check_storage`."""
    damaged = {}
    for index in finished_episodes(root):
        try:
            check_storage(episode_dir(root, index))
        except DamagedDataError as err:
            damaged[index] = str(err)
    return damaged


def remove_partial(root: str | os.PathLike) -> list[str]:
    """Delete leftover ``.tmp-*`` episode folders of an interrupted run; return their names."""
    folder = Path(root) / EPISODES
    names = [p.name for p in folder.glob(".tmp-*")] if folder.exists() else []
    for name in names:
        shutil.rmtree(folder / name)
    return names


def read_manifest(root: str | os.PathLike) -> dict | None:
    """The manifest of a dataset folder (``None`` when there is none yet)."""
    path = Path(root) / MANIFEST
    if not path.exists():
        return None
    manifest = _read_json(path)
    if not isinstance(manifest, dict) or "episodes" not in manifest:
        raise DamagedDataError(f"{path}: not a dataset manifest (no 'episodes' entry)")
    return manifest


def write_manifest(root: str | os.PathLike, manifest: dict) -> None:
    """Rewrite the manifest atomically (:func:`write_json_atomic`)."""
    write_json_atomic(Path(root) / MANIFEST, manifest)


def _check_episodes(root: str | os.PathLike, indices: list[int]) -> list[int]:
    lengths = []
    for index in indices:
        try:
            lengths.append(check_storage(episode_dir(root, index)))
        except DamagedDataError as err:
            raise DamagedDataError(f"episode {index} is damaged: {err}; {REPAIR_HINT}") from err
    return lengths


def merge_episodes(root: str | os.PathLike, indices: list[int]) -> Path:
    """Write the listed episodes back to back into ``DIR/buffer``; return it.

    The buffer is built in a fresh ``.tmp-buffer-*`` folder and renamed into place; the
    caller holds :func:`dataset_lock` (as :func:`merged_storage` does). The text leaves (the
    ``"language_instruction"`` of each row) are written once at the end, from every episode:
    TorchRL's ``LazyMemmapStorage`` keeps the strings of its first write for all rows, so
    episodes collected with different instructions would otherwise all read the first one's.
    """
    if not indices:
        raise ValueError(f"indices: no finished episodes under {root}")
    root = Path(root)
    lengths = _check_episodes(root, indices)
    sizes = [p.stat().st_size for i in indices for p in episode_dir(root, i).rglob("*.memmap")]
    require_free_space(root, sum(sizes), "the merged buffer")
    for stale in [*root.glob(f".tmp-{BUFFER}*"), *root.glob(f".old-{BUFFER}*")]:
        shutil.rmtree(stale, ignore_errors=True)  # left by a killed rebuild (we hold the lock)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{BUFFER}-", dir=root))
    try:
        storage = LazyMemmapStorage(sum(lengths), scratch_dir=tmp)
        start = 0
        texts: dict = {}
        for index, length in zip(indices, lengths, strict=True):  # one episode in memory at once
            td = read_episode(root, index)
            storage.set(torch.arange(start, start + length), td)
            for key in td.keys(include_nested=True):
                value = td.get(key)
                if isinstance(value, (NonTensorData, NonTensorStack)):
                    texts.setdefault(key, []).extend(value.tolist())
            start += length
        merged = storage._storage  # the memory-mapped TensorDict (no public setter for texts)
        merged.unlock_()
        for key, values in texts.items():
            merged.set(key, NonTensorStack.from_list(values))
        merged.lock_()
        storage.dumps(tmp)
        with open(tmp / "episodes.json", "w") as f:
            json.dump(indices, f)
        final = root / BUFFER
        old = Path(tempfile.mkdtemp(prefix=f".old-{BUFFER}-", dir=root))
        if final.exists():
            os.rename(final, old / BUFFER)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
    return final


def _merged_indices(buffer: Path) -> list[int] | None:
    """The episodes an intact merged buffer holds; ``None`` when it is missing or damaged."""
    try:
        merged = _read_json(buffer / "episodes.json")
        check_storage(buffer)
    except DamagedDataError:
        return None
    return merged


def merged_storage(root: str | os.PathLike) -> LazyMemmapStorage:
    """The merged buffer's storage (memory-mapped), rebuilt first if the episodes changed or the
    buffer is damaged; a damaged episode is a :class:`DamagedDataError` naming it.

    Holds :func:`dataset_lock` while checking, rebuilding and mapping, so that concurrent
    readers and a running ``collect`` never see each other's half-written files.
    """
    buffer = Path(root) / BUFFER
    if not finished_episodes(root):
        raise ValueError(f"path: no finished episodes under {root}")
    with dataset_lock(root):
        indices = finished_episodes(root)
        _check_episodes(root, indices)
        if _merged_indices(buffer) != indices:
            merge_episodes(root, indices)
        return load_storage(buffer)
