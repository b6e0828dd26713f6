"""Scalar logging through TorchRL's loggers and the training progress bar.

``make_logger(kind, out_dir)`` returns a ``torchrl.record.loggers`` logger writing under
``out_dir/logs`` (for ``"csv"``: one ``out_dir/logs/scalars/<name>.csv`` per scalar, rows
``step,value``), or ``None`` for ``"none"``. A resumed run appends to the same files; rows
logged after the resumed checkpoint by the interrupted run are dropped first
(:func:`trim_csv`), so every step appears once.

The progress bar (tqdm: loss, steps/s, ETA) is shown on rank 0 only, and only when stderr is
a terminal and ``RECAT_RL_NO_PROGRESS`` is not ``1``.

Examples:
    >>> import tempfile
    >>> out = tempfile.mkdtemp()
    >>> logger = make_logger("csv", out)
    >>> logger.log_scalar("loss", 0.5, step=1)
    >>> logger.log_scalar("loss", 0.25, step=2)
    >>> trim_csv(out, 1)
    >>> read_csv(out, "loss")
    [(1, 0.5)]
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from torchrl.record.loggers import Logger, get_logger
from tqdm import tqdm

from recat_rl.files import write_text_atomic

LOGS = "logs"
NO_PROGRESS_ENV = "RECAT_RL_NO_PROGRESS"


def make_logger(kind: str, out_dir: str | os.PathLike) -> Logger | None:
    """A TorchRL logger of ``kind`` (csv, tensorboard, wandb) under ``out_dir/logs``."""
    if kind == "none":
        return None
    return get_logger(kind, logger_name=str(out_dir), experiment_name=LOGS)


def _csv_files(out_dir: str | os.PathLike) -> list[Path]:
    return sorted((Path(out_dir) / LOGS / "scalars").rglob("*.csv"))


def read_csv(out_dir: str | os.PathLike, name: str) -> list[tuple[int, float]]:
    """The ``(step, value)`` rows a CSV logger wrote for scalar ``name``."""
    path = Path(out_dir) / LOGS / "scalars" / f"{name}.csv"
    if not path.is_file():
        raise ValueError(f"name: no CSV log for scalar {name!r} at {path}")
    rows = []
    for line in path.read_text().splitlines():
        step, value = line.split(",")
        rows.append((int(step), float(value)))
    return rows


def trim_csv(out_dir: str | os.PathLike, step: int) -> None:
    """Drop the rows after ``step`` from every CSV log under ``out_dir`` (atomic rewrite)."""
    for path in _csv_files(out_dir):
        lines = path.read_text().splitlines()
        kept = [line for line in lines if int(line.split(",")[0]) <= step]
        if len(kept) == len(lines):
            continue
        write_text_atomic(path, "".join(line + "\n" for line in kept))


def progress_enabled(is_main: bool) -> bool:
    """Whether to draw the progress bar in this process (module docstring)."""
    return is_main and os.environ.get(NO_PROGRESS_ENV) != "1" and sys.stderr.isatty()


def progress_bar(total: int, initial: int, enabled: bool) -> tqdm:
    """tqdm over training steps; shows steps/s and ETA, the loss goes in its postfix."""
    return tqdm(total=total, initial=initial, disable=not enabled, unit="step", dynamic_ncols=True)
