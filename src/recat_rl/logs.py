"""Library-wide logging helpers (usable from every layer).

TorchRL logs an INFO line per replay-buffer storage it creates (one per collected episode and
per dataset read), which breaks the progress bars of ``recat-rl collect`` and ``train``;
:func:`quiet_torchrl` holds them back for a block and restores the logger after.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator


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
