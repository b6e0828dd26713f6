"""Random, non-overlapping table positions with per-object overrides, and their jitter.

Examples:
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> xy = sample_layout(rng, {"a": 0.0, "b": 0.2}, {"b": (0.5, 0.1)})
    >>> xy["b"].tolist()
    [0.5, 0.1]
    >>> moved = jitter_layout(rng, xy, {"a": 0.0, "b": 0.2}, 0.03, keep=("b",))
    >>> bool(np.abs(moved["a"] - xy["a"]).max() <= 0.03), moved["b"].tolist()
    (True, [0.5, 0.1])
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


def jitter_layout(
    rng: np.random.Generator,
    scene: dict[str, np.ndarray],
    spacing: dict[str, float],
    jitter: float,
    keep: tuple[str, ...] = (),
) -> dict[str, np.ndarray]:
    """``scene`` with every position but those in ``keep`` moved by an offset drawn uniformly
    from ``[-jitter, jitter]^2``; the offsets are redrawn until every name is again at least its
    ``spacing`` from the earlier ones (in the order of ``spacing``)."""
    if not (isinstance(jitter, float | int) and 0.0 <= jitter <= 0.1):
        raise ValueError(f"jitter: expected a distance in [0, 0.1] m, got {jitter!r}")
    names = list(spacing)
    for _ in range(1000):
        out = {
            k: scene[k] if k in keep else scene[k] + rng.uniform(-jitter, jitter, 2) for k in names
        }
        if all(
            np.linalg.norm(out[k] - out[q]) >= spacing[k]
            for i, k in enumerate(names)
            for q in names[:i]
        ):
            return out
    raise RuntimeError(f"jitter_layout: no jitter of {jitter} m keeps the spacing {spacing}")
