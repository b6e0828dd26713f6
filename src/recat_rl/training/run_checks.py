"""Checks of a ``recat-rl train`` command, made before anything is written.

:func:`check_run` refuses, with a ``ValueError`` naming what differs, every command that
``train`` would refuse after having written into the run folder: a new run into a folder that
holds a checkpoint (without ``resume``), a dataset whose dimensions or cameras contradict the
policy options, and, on ``resume``, policy fields or step-math fields (``RESUME_FIELDS``)
that differ from the checkpoint's, a checkpoint beyond ``train.steps``, or another dataset
than the run's. A run's datasets are recorded in ``RUN/dataset.json`` (:func:`record_dataset`:
a list of :func:`~recat_rl.data.dataset_identity` entries, the last one current); resuming on
a dataset with another task or manifest hash is refused unless ``allow_other_data``.

Examples:
    >>> from recat_rl.training.imitation import ImitationConfig
    >>> check_run(ImitationConfig(data="/nonexistent"))
    Traceback (most recent call last):
    ...
    ValueError: path: no finished episodes under /nonexistent
    >>> differences({"a": 1, "b": 2, "c": 3}, {"a": 1, "b": 5, "c": 3})
    'b: 2 -> 5'
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from recat_rl.data.dataset import dataset_identity
from recat_rl.files import write_json_atomic
from recat_rl.modules.configuration import PolicyConfig
from recat_rl.training.checkpoint import latest_checkpoint, load_checkpoint
from recat_rl.training.data import EpisodeBatches
from recat_rl.training.imitation import ImitationConfig
from recat_rl.training.trainer import RESUME_FIELDS

DATASET = "dataset.json"


def differences(saved: dict, given: dict) -> str:
    """``"field: saved -> given, ..."`` for the fields (of either dict) whose values differ."""
    names = [*saved, *(k for k in given if k not in saved)]
    return ", ".join(
        f"{k}: {saved.get(k)!r} -> {given.get(k)!r}" for k in names if saved.get(k) != given.get(k)
    )


def recorded_datasets(run_dir: str | os.PathLike) -> list[dict]:
    """The datasets a run was trained on (``RUN/dataset.json``), oldest first."""
    path = Path(run_dir) / DATASET
    return json.loads(path.read_text()) if path.is_file() else []


def record_dataset(run_dir: str | os.PathLike, identity: dict) -> None:
    """Append ``identity`` to ``RUN/dataset.json`` unless it is already the current one."""
    history = recorded_datasets(run_dir)
    if not history or history[-1] != identity:
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(run_dir) / DATASET, [*history, identity])


def _same_data(a: dict, b: dict) -> bool:
    return (a.get("task"), a.get("manifest_sha256")) == (b.get("task"), b.get("manifest_sha256"))


def check_run(config: ImitationConfig, *, allow_other_data: bool = False) -> dict:
    """Refuse what ``train(config)`` would refuse (module docstring), writing nothing; return
    the dataset's identity (with its resolved ``path``)."""
    out = Path(config.train.out_dir)
    policy = config.policy.for_data(EpisodeBatches(config.data, config.train.batch_size))
    identity = {**dataset_identity(config.data), "path": str(Path(config.data).resolve())}
    latest = latest_checkpoint(out)
    if not config.resume:
        if latest is not None:
            raise ValueError(
                f"out_dir: {out} already holds checkpoint {latest}; pass --resume to continue "
                "it, or choose a new --train.out-dir"
            )
        return identity
    ckpt = load_checkpoint(out)
    path = ckpt.trainer_state["path"]
    changed = differences(PolicyConfig.from_dict(ckpt.config).flat_dict(), policy.flat_dict())
    if changed:
        raise ValueError(f"policy: differs from checkpoint {path} in {changed}")
    saved = ckpt.trainer_state["train_config"]
    changed = differences(
        {f: saved.get(f) for f in RESUME_FIELDS},
        {f: getattr(config.train, f) for f in RESUME_FIELDS},
    )
    if changed:
        raise ValueError(f"train: differs from checkpoint {path} in {changed}")
    if ckpt.trainer_state["step"] > config.train.steps:
        raise ValueError(
            f"train.steps: checkpoint {path} is at step {ckpt.trainer_state['step']}, beyond "
            f"steps={config.train.steps}"
        )
    history = recorded_datasets(out)
    if history and not _same_data(history[-1], identity) and not allow_other_data:
        was = history[-1]
        raise ValueError(
            f"data: {out} was trained on {was['path']} (task {was['task']!r}, "
            f"{was['episodes']} episodes, manifest sha256 {was['manifest_sha256'][:12]}), not "
            f"{identity['path']} (task {identity['task']!r}, {identity['episodes']} episodes, "
            f"manifest sha256 {identity['manifest_sha256'][:12]}); pass --allow-other-data to "
            "continue on it"
        )
    return identity
