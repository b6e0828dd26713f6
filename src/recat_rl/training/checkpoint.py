"""Training checkpoints on disk: a pretrained folder with the trainer's state on top, written
atomically, loaded with checks.

Layout of a run folder ``RUN``::

    RUN/checkpoints/step_<N>/config.json         the model config (rebuilds the model)   } a pretrained
    RUN/checkpoints/step_<N>/model.safetensors   the model's state dict (safetensors)    } folder
    RUN/checkpoints/step_<N>/ema.safetensors     the EMA weights, same keys (when EMA is on)
    RUN/checkpoints/step_<N>/extra.safetensors   caller tensors (optional)
    RUN/checkpoints/step_<N>/train_config.json   the resolved ``TrainConfig``
    RUN/checkpoints/step_<N>/trainer_state.pt    step, optimizer, scheduler, RNG states, ...
    RUN/checkpoints/latest                       text file: the name of the newest step folder

``config.json`` and ``model.safetensors`` are written by the pretrained folder's own writer
(:func:`recat_rl.modules.pretrained.write_pretrained`; tied tensors stored once), so a step
folder of a policy run loads with ``ChunkedPolicy.from_pretrained(step_folder)`` (or of the run
folder: its latest step; ``ema=True`` for the EMA weights). Folders written before (tied tensors
stored as copies under every name) load the same way.

Crash safety: a checkpoint is written into ``checkpoints/.tmp-step_<N>``, each file flushed
and fsynced, then the folder is renamed to ``step_<N>`` (``os.replace``, atomic on POSIX), and
only then ``latest`` is rewritten through a temporary file and ``os.replace``. A crash at any
point leaves ``latest`` naming a complete checkpoint; ``.tmp-*`` leftovers are never read and
are removed by the next save. ``latest`` is the only authority: a step folder it does not
name (one renamed in just before a crash) is not picked up.

``load_checkpoint`` checks every file and raises :class:`CheckpointError` naming the file and
what is wrong (missing, truncated safetensors, bad JSON, unreadable state).

Examples:
    >>> import tempfile, torch
    >>> run = tempfile.mkdtemp()
    >>> path = save_checkpoint(run, 3, model_state={"w": torch.ones(2)}, model_config={"d": 2},
    ...                        train_config={"steps": 3}, trainer_state={"step": 3})
    >>> path.name, latest_checkpoint(run) == path
    ('step_3', True)
    >>> state_dict, config, trainer_state = load_checkpoint(run)
    >>> state_dict["w"].tolist(), config, trainer_state["step"]
    ([1.0, 1.0], {'d': 2}, 3)
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import NamedTuple

import torch

from recat_rl.files import fsync, write_json_atomic, write_text_atomic
from recat_rl.modules.pretrained import (  # re-exported: the format's names and its error
    CHECKPOINTS,
    CONFIG,
    LATEST,
    CheckpointError,
    find_pretrained,
    latest_checkpoint,
    read_json,
    read_weights,
    save_weights,
    write_pretrained,
)
from recat_rl.modules.pretrained import EMA_WEIGHTS as EMA
from recat_rl.modules.pretrained import STEP_PREFIX as PREFIX
from recat_rl.modules.pretrained import WEIGHTS as MODEL

EXTRA = "extra.safetensors"
TRAIN_CONFIG = "train_config.json"
STATE = "trainer_state.pt"
TMP = ".tmp-"


class Checkpoint(NamedTuple):
    """What ``load_checkpoint`` returns.

    ``state_dict`` holds the tensors of ``model.safetensors`` (a tensor tied under several names
    is there once: load it with :func:`recat_rl.modules.pretrained.load_weights`).
    ``trainer_state`` is the saved ``trainer_state.pt`` dict (the caller's entries, ``"step"``,
    ``"ema_on"``, ``"extra_on"``) plus ``"ema"`` (the tensors of ``ema.safetensors``
    or ``None``), ``"extra_state"`` (dict of tensors or ``None``), ``"train_config"`` (dict)
    and ``"path"`` (the step folder).
    """

    state_dict: dict[str, torch.Tensor]
    config: dict
    trainer_state: dict


def checkpoint_dir(run_dir: str | os.PathLike, step: int) -> Path:
    """``run_dir/checkpoints/step_<step>``."""
    return Path(run_dir) / CHECKPOINTS / f"{PREFIX}{step}"


def step_of(folder: Path) -> int | None:
    """The step of a checkpoint folder ``step_<step>`` (``None`` for any other name)."""
    suffix = folder.name[len(PREFIX) :]
    return int(suffix) if folder.name.startswith(PREFIX) and suffix.isdigit() else None


def list_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """Complete (renamed-into-place) step folders under ``run_dir``, oldest first."""
    root = Path(run_dir) / CHECKPOINTS
    if not root.is_dir():
        return []
    folders = [p for p in root.iterdir() if p.is_dir() and step_of(p) is not None]
    return sorted(folders, key=step_of)


def remove_partial(run_dir: str | os.PathLike) -> list[str]:
    """Delete ``.tmp-*`` leftovers of an interrupted save; return their names."""
    root = Path(run_dir) / CHECKPOINTS
    names = sorted(p.name for p in root.glob(f"{TMP}*")) if root.is_dir() else []
    for name in names:
        path = root / name
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()
    return names


def save_checkpoint(
    run_dir: str | os.PathLike,
    step: int,
    *,
    model_state: Mapping[str, torch.Tensor],
    model_config: dict,
    train_config: dict,
    trainer_state: dict,
    ema_state: Mapping[str, torch.Tensor] | None = None,
    extra_state: Mapping[str, torch.Tensor] | None = None,
    keep_last: int = 2,
    before_publish: Callable[[Path], None] | None = None,
) -> Path:
    """Write checkpoint ``step`` atomically (module docstring), prune to ``keep_last``; return it.

    ``before_publish(tmp_folder)`` is called once the temporary folder is complete and
    fsynced, just before it is renamed into place: the hook through which tests crash or kill
    a save at its most delicate point.
    """
    if keep_last < 1:
        raise ValueError(f"keep_last: expected an integer >= 1, got {keep_last}")
    root = Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = checkpoint_dir(run_dir, step)
    current = latest_checkpoint(run_dir)
    if current is not None and current.name == final.name:
        raise ValueError(f"step: {final} is the latest checkpoint; refusing to overwrite it")
    remove_partial(run_dir)
    tmp = root / f"{TMP}{final.name}"
    tmp.mkdir()
    trainer_state = {
        **trainer_state,
        "step": step,
        "ema_on": ema_state is not None,
        "extra_on": extra_state is not None,
    }
    write_pretrained(tmp, model_config, model_state)
    if ema_state is not None:
        save_weights(ema_state, tmp / EMA)
    if extra_state is not None:
        save_weights(extra_state, tmp / EXTRA)
    torch.save(trainer_state, tmp / STATE)
    fsync(tmp / STATE)
    write_json_atomic(tmp / TRAIN_CONFIG, train_config)
    fsync(tmp)
    if before_publish is not None:
        before_publish(tmp)
    if final.exists():  # renamed in by a run that crashed before updating `latest`
        stale = root / f"{TMP}old-{final.name}"
        os.replace(final, stale)
        shutil.rmtree(stale)
    os.replace(tmp, final)
    fsync(root)
    write_text_atomic(root / LATEST, final.name + "\n")
    for old in list_checkpoints(run_dir)[:-keep_last]:
        if old != final:
            shutil.rmtree(old)
    return final


def _require(path: Path) -> Path:
    if not path.is_file():
        raise CheckpointError(f"{path}: missing (checkpoint incomplete)")
    return path


def load_checkpoint(path_or_run_dir: str | os.PathLike) -> Checkpoint:
    """Load a step folder, or the latest checkpoint of a run folder, checking every file.

    Returns ``(state_dict, config, trainer_state)`` (:class:`Checkpoint`); raises
    :class:`CheckpointError` naming the file that is missing or corrupt.
    """
    folder = find_pretrained(path_or_run_dir)
    state_dict = read_weights(folder / MODEL)
    config = read_json(folder / CONFIG)
    train_config = read_json(folder / TRAIN_CONFIG)
    state_path = _require(folder / STATE)
    try:
        trainer_state = torch.load(state_path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(f"{state_path}: unreadable trainer state ({err})") from err
    if not isinstance(trainer_state, dict) or "step" not in trainer_state:
        raise CheckpointError(f"{state_path}: expected a dict with a 'step' entry")
    if trainer_state["step"] != step_of(folder):
        raise CheckpointError(
            f"{state_path}: holds step {trainer_state['step']}, but the folder is {folder.name}"
        )
    trainer_state["ema"] = read_weights(folder / EMA) if trainer_state.get("ema_on") else None
    has_extra = trainer_state.get("extra_on")
    trainer_state["extra_state"] = read_weights(folder / EXTRA) if has_extra else None
    trainer_state["train_config"] = train_config
    trainer_state["path"] = str(folder)
    return Checkpoint(state_dict, config, trainer_state)
