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


def code_version() -> str | None:
    """The commit of the ``recat_rl`` source a measurement ran (``git describe --always
    --dirty``: ``-dirty`` when it had uncommitted changes), ``None`` outside a git checkout."""
    try:
        done = subprocess.run(
            ["git", "-C", str(Path(__file__).parent), "describe", "--always", "--dirty"],
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    if done.returncode != 0:
        return None
    return done.stdout.strip() or None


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
