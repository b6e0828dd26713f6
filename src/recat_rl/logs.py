"""Library-wide logging helpers (usable from every layer).

:func:`machine` is what every results file records about the machine it was measured on, and
about the code (its commit).

TorchRL logs an INFO line per replay-buffer storage it creates (one per collected episode and
per dataset read), which breaks the progress bars of ``recat-rl collect`` and ``train``;
:func:`quiet_torchrl` holds them back for a block and restores the logger after.
"""

from __future__ import annotations

import contextlib
import logging
import os
import platform
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch


@contextlib.contextmanager
def quiet_torchrl() -> Iterator[None]:
    """Within the block, the ``torchrl`` logger shows warnings and errors only (its level is
    restored after).

    Examples:
        >>> import logging
        >>> with quiet_torchrl():
        ...     logging.getLogger("torchrl").isEnabledFor(logging.INFO)
        False
    """
    logger = logging.getLogger("torchrl")
    level = logger.level
    logger.setLevel(max(level, logging.WARNING))
    try:
        yield
    finally:
        logger.setLevel(level)


def code_version(path: str | os.PathLike | None = None) -> str | None:
    """The commit of the git checkout holding ``path`` (default: the ``recat_rl`` source), its
    first 12 hex digits, with ``-dirty`` when tracked files other than the benchmarks' outputs
    (``benchmarks/results/``) have uncommitted changes; ``None`` outside a git checkout (an
    installed wheel) or without git."""
    where = str(Path(__file__).parent if path is None else path)

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(
                ["git", "-C", where, *args], capture_output=True, text=True, timeout=10
            )
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "--short=12", "HEAD")
    if not commit:
        return None
    dirty = git(
        "status", "--porcelain", "--untracked-files=no", "--",
        ":(top)", ":(top,exclude)benchmarks/results",
    )  # fmt: skip
    return f"{commit}-dirty" if dirty else commit


def machine() -> dict[str, Any]:
    """What a measurement ran on and with: platform, CPU, torch and its threads, the GPU (or
    ``None``), the load average when it was taken (timings on a shared machine are only
    comparable within one run) and the code's commit (:func:`code_version`).

    Examples:
        >>> sorted(machine())  # doctest: +NORMALIZE_WHITESPACE
        ['code', 'cpu_count', 'cuda', 'load_average_1_5_15min', 'platform', 'processor',
         'threads', 'torch']
    """
    return {
        "code": code_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "load_average_1_5_15min": os.getloadavg(),
    }
