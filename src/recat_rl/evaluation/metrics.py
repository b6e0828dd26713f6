"""Evaluation metrics: Wilson intervals, SPARC smoothness, latency statistics.

- :func:`wilson_interval`: the Wilson score interval of a binomial success rate (the paper's
  "95% Wilson CI").
- :func:`sparc` / :func:`joint_sparc`: the spectral arc length of a speed profile
  (Balasubramanian et al. 2012, 2015), and its mean over the joints of a joint-velocity
  profile (the paper's smoothness metric). Higher (closer to 0) is smoother.
- :func:`latency_stats`: median, 95th percentile and rate of per-step policy latencies.

Examples:
    >>> low, high = wilson_interval(5, 60)
    >>> round(100 * low, 1), round(100 * high, 1)
    (3.6, 18.1)
    >>> import numpy as np
    >>> t = np.linspace(0.0, 1.0, 101)
    >>> round(sparc(30 * t**2 * (1 - t) ** 2, dt=0.01), 2)
    -1.41
    >>> latency_stats([0.01, 0.01, 0.02])["median_ms"]
    10.0
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from statistics import NormalDist

import numpy as np


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` of the success rate ``p = successes / n``.

    With ``z`` the two-sided normal quantile of ``confidence``
    (``z = Phi^-1(1/2 + confidence/2)``, 1.96 for 95%):

        center = (p + z^2 / (2n)) / (1 + z^2 / n)
        half   = z * sqrt(p (1 - p) / n + z^2 / (4 n^2)) / (1 + z^2 / n)
        (low, high) = (center - half, center + half), clipped to [0, 1] (exactly 0 for
        no success and 1 for all successes)

    Examples:
        >>> [round(x, 4) for x in wilson_interval(10, 20)]
        [0.2993, 0.7007]
        >>> wilson_interval(0, 0)
        Traceback (most recent call last):
        ...
        ValueError: n: expected at least one trial, got 0
    """
    for name, value in (("successes", successes), ("n", n)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{name}: expected an int, got {value!r}")
    if n < 1:
        raise ValueError(f"n: expected at least one trial, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes: expected an int in [0, n={n}], got {successes}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a probability in (0, 1), got {confidence!r}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    p = successes / n
    denom = 1.0 + z * z / n
    center = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, center - half)
    high = 1.0 if successes == n else min(1.0, center + half)
    return low, high


def sparc(
    speed: Sequence[float] | np.ndarray,
    dt: float,
    *,
    fc: float = 10.0,
    amplitude_threshold: float = 0.05,
    padlevel: int = 4,
) -> float:
    """Spectral arc length (SPARC) of a speed profile ``speed [T]`` sampled every ``dt`` s.

    1. ``V(f) = |FFT(speed)|`` zero-padded to ``2^(ceil(log2 T) + padlevel)`` points, normalised
       by its maximum, ``Vn = V / max V``;
    2. keep the frequencies ``0 <= f <= min(fc, 1 / (2 dt))`` (the Nyquist frequency caps
       ``fc``: at 15 Hz control nothing above 7.5 Hz is sampled), then cut that band to the
       first and last frequency where ``Vn >= amplitude_threshold``, giving ``[f_0, f_c]``;
    3. ``SPARC = -sum_i sqrt((df_i / (f_c - f_0))^2 + dVn_i^2)``, the negative arc length of the
       normalised spectrum over the normalised frequency axis.

    Smooth profiles have a compact spectrum: a minimum-jerk movement scores -1.41 with the
    default threshold (-1.64 with ``amplitude_threshold=0.01``), close to the -1.414 of the
    Gaussian speed profile in Balasubramanian et al.'s reference example; jerky, noisy or
    segmented profiles score lower. Raises ``ValueError`` for a profile that is all zeros
    (SPARC is undefined for no movement) or too short.

    Examples:
        >>> import numpy as np
        >>> t = np.linspace(0.0, 1.0, 201)
        >>> def min_jerk(u):  # speed of a minimum-jerk movement over u in [0, 1]
        ...     return np.where((u >= 0) & (u <= 1), 30 * u**2 * (1 - u) ** 2, 0.0)
        >>> round(sparc(min_jerk(t), 0.005), 3)  # one smooth movement
        -1.406
        >>> round(sparc(min_jerk(2 * t) + min_jerk(2 * t - 1), 0.005), 3)  # two sub-movements
        -2.245
    """
    v = np.asarray(speed, dtype=np.float64)
    if v.ndim != 1 or v.shape[0] < 2:
        raise ValueError(f"speed: expected a 1-d profile [T] with T >= 2, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("speed: expected finite values")
    if not (isinstance(dt, (int, float)) and dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt: expected a positive sample period in s, got {dt!r}")
    if not fc > 0:
        raise ValueError(f"fc: expected a positive cut-off frequency in Hz, got {fc!r}")
    if not 0.0 < amplitude_threshold < 1.0:
        raise ValueError(
            f"amplitude_threshold: expected a value in (0, 1), got {amplitude_threshold!r}"
        )
    if not isinstance(padlevel, int) or padlevel < 0:
        raise ValueError(f"padlevel: expected a non-negative int, got {padlevel!r}")
    nfft = 2 ** (math.ceil(math.log2(v.shape[0])) + padlevel)
    magnitude = np.abs(np.fft.rfft(v, nfft))
    peak = magnitude.max()
    if peak == 0.0:
        raise ValueError("speed: all zeros; SPARC is undefined for a profile without movement")
    freqs = np.fft.rfftfreq(nfft, dt)
    band = freqs <= min(fc, 0.5 / dt)
    f, m = freqs[band], magnitude[band] / peak
    above = np.flatnonzero(m >= amplitude_threshold)
    f, m = f[above[0] : above[-1] + 1], m[above[0] : above[-1] + 1]
    if f.shape[0] < 2:
        raise ValueError(
            f"fc: the band [0, {min(fc, 0.5 / dt)}] Hz holds a single spectral bin above the "
            "threshold; raise fc or padlevel"
        )
    df = np.diff(f) / (f[-1] - f[0])
    return float(-np.sqrt(df**2 + np.diff(m) ** 2).sum())


def joint_sparc(
    joint_velocities: np.ndarray, dt: float, *, min_speed: float = 1e-3, **options: float
) -> float:
    """Mean SPARC over the joints of ``joint_velocities [T, J]`` (rad/s), sampled every ``dt``.

    Each joint's speed profile is ``|v_j(t)|``; joints whose peak speed stays below
    ``min_speed`` (a joint that did not move: SPARC undefined) are left out of the mean, and
    the result is ``nan`` when no joint moved. ``options`` go to :func:`sparc`.

    Examples:
        >>> import numpy as np
        >>> t = np.linspace(0.0, 1.0, 101)
        >>> v = np.stack([30 * t**2 * (1 - t) ** 2, np.zeros_like(t)], axis=1)
        >>> round(joint_sparc(v, 0.01), 2)
        -1.41
    """
    v = np.asarray(joint_velocities, dtype=np.float64)
    if v.ndim != 2 or v.shape[0] < 2 or v.shape[1] < 1:
        raise ValueError(
            f"joint_velocities: expected shape [T, J] with T >= 2, J >= 1, got {v.shape}"
        )
    speeds = np.abs(v)
    moving = [j for j in range(v.shape[1]) if speeds[:, j].max() >= min_speed]
    if not moving:
        return float("nan")
    return float(np.mean([sparc(speeds[:, j], dt, **options) for j in moving]))


def latency_stats(seconds: Sequence[float]) -> dict[str, float]:
    """Summary of per-call latencies given in seconds.

    Returns ``median_ms``, ``p95_ms`` (95th percentile, linear interpolation), ``mean_ms``,
    ``rate_hz = 1000 / median_ms`` (the reciprocal of the latency, as in the paper) and
    ``calls`` (the number of measurements).

    Examples:
        >>> stats = latency_stats([0.05, 0.05, 0.05, 0.25])
        >>> stats["median_ms"], stats["rate_hz"], stats["calls"]
        (50.0, 20.0, 4)
    """
    s = np.asarray(list(seconds), dtype=np.float64)
    if s.ndim != 1 or s.shape[0] == 0:
        raise ValueError(f"seconds: expected a non-empty list of latencies, got shape {s.shape}")
    if not (np.isfinite(s).all() and (s >= 0).all()):
        raise ValueError("seconds: expected finite, non-negative latencies")
    median = float(np.median(s)) * 1e3
    return {
        "median_ms": median,
        "p95_ms": float(np.percentile(s, 95)) * 1e3,
        "mean_ms": float(s.mean()) * 1e3,
        "rate_hz": 1e3 / median if median > 0 else math.inf,
        "calls": int(s.shape[0]),
    }
