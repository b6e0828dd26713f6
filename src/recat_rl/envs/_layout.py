"""Random, non-overlapping table positions with per-object overrides.

Examples:
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> xy = sample_layout(rng, {"a": 0.0, "b": 0.2}, {"b": (0.5, 0.1)})
    >>> xy["b"].tolist()
    [0.5, 0.1]
"""

from __future__ import annotations

from typing import Any

import numpy as np

XY_LOW, XY_HIGH = (0.35, -0.3), (0.65, 0.3)


def sample_layout(
    rng: np.random.Generator,
    spacing: dict[str, float],
    given: dict[str, Any],
    low: tuple[float, float] = XY_LOW,
    high: tuple[float, float] = XY_HIGH,
) -> dict[str, np.ndarray]:
    """Positions for the names of ``spacing`` (in order), each at least its spacing from the
    earlier ones; a name in ``given`` takes that position (a pair of floats) instead."""
    out: dict[str, np.ndarray] = {}
    for name, dist in spacing.items():
        if name in given:
            xy = np.asarray(given[name], dtype=float)
            if xy.shape != (2,) or not np.isfinite(xy).all():
                raise ValueError(f"{name}: expected a pair of finite floats, got {given[name]!r}")
            out[name] = xy
            continue
        for _ in range(1000):
            xy = rng.uniform(low, high)
            if all(np.linalg.norm(xy - q) >= dist for q in out.values()):
                out[name] = xy
                break
        else:
            raise RuntimeError(f"sample_layout: no room for {name!r}")
    return out
