"""Action normalization with dataset statistics, stored with the model.

``ActionNormalizer`` keeps per-dimension statistics of a ``d_a``-dim quantity as buffers (so
they travel in ``state_dict``) and maps it to the space the flow is trained in:

- ``mode="mean_std"``: ``y = (x - mean) / max(std, eps)``;
- ``mode="min_max"``: ``[min, max] -> [-1, 1]``: ``y = (x - c) / h`` with ``c = (max + min) / 2``,
  ``h = max((max - min) / 2, eps)``;
- ``mode="quantile"``: the same with ``q01`` / ``q99`` in place of ``min`` / ``max``
  (the data layer's ``recat_rl.data.stats`` computes all six statistics).

``unnormalize`` inverts ``normalize``. A zero std or range (a dimension that never moves) is
floored at ``eps`` (default ``1e-6``) rather than replaced by 1: the dimension normalizes to 0
and anything the model outputs for it un-normalizes to (within ``eps`` of) the constant value.

A normalizer built without statistics is *unfitted*: its buffers hold NaN and ``normalize`` /
``unnormalize`` raise ``ValueError("statistics missing: ...")`` until statistics are set
(:meth:`set_stats`, :meth:`from_stats`, or ``load_state_dict`` of a fitted one).

Examples:
    >>> import torch
    >>> stats = {"mean": torch.tensor([1.0, -2.0]), "std": torch.tensor([2.0, 0.5])}
    >>> norm = ActionNormalizer.from_stats(stats)
    >>> x = torch.tensor([[3.0, -2.0]])
    >>> norm.normalize(x).tolist()
    [[1.0, 0.0]]
    >>> torch.allclose(norm.unnormalize(norm.normalize(x)), x)
    True
    >>> mm = ActionNormalizer.from_stats({"min": torch.zeros(2), "max": torch.ones(2) * 4},
    ...                                  mode="min_max")
    >>> mm.normalize(torch.tensor([[0.0, 4.0]])).tolist()
    [[-1.0, 1.0]]
    >>> ActionNormalizer(2).fitted
    False
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

STAT_KEYS = ("mean", "std", "min", "max", "q01", "q99")
MODES: dict[str, tuple[str, str]] = {
    "mean_std": ("mean", "std"),
    "min_max": ("min", "max"),
    "quantile": ("q01", "q99"),
}


class ActionNormalizer(nn.Module):
    """Per-dimension normalization of a ``[..., action_dim]`` quantity (see the module docstring).

    Args:
        action_dim: size of the last dimension.
        mode: ``"mean_std"``, ``"min_max"`` or ``"quantile"``.
        stats: optional statistics ``{name: Tensor[action_dim]}`` with names from
            ``mean, std, min, max, q01, q99``; those the mode needs must be present.
        eps: floor of the std / half range.
    """

    def __init__(
        self,
        action_dim: int,
        mode: str = "mean_std",
        stats: Mapping[str, torch.Tensor] | None = None,
        eps: float = 1e-6,
    ) -> None:
        super().__init__()
        if mode not in MODES:
            raise ValueError(
                f"mode: unknown normalization mode {mode!r}; expected one of {list(MODES)}"
            )
        if action_dim < 1:
            raise ValueError(f"action_dim: expected an int >= 1, got {action_dim}")
        if not eps > 0:
            raise ValueError(f"eps: expected > 0, got {eps}")
        self.action_dim, self.mode, self.eps = action_dim, mode, eps
        for key in STAT_KEYS:
            self.register_buffer(key, torch.full((action_dim,), float("nan")))
        if stats is not None:
            self.set_stats(stats)

    @classmethod
    def from_stats(
        cls,
        stats: Mapping[str, torch.Tensor],
        mode: str = "mean_std",
        action_dim: int | None = None,
        eps: float = 1e-6,
    ) -> ActionNormalizer:
        """A fitted normalizer; ``action_dim`` defaults to the statistics' length (and, when
        given, must equal it)."""
        if mode not in MODES:
            raise ValueError(
                f"mode: unknown normalization mode {mode!r}; expected one of {list(MODES)}"
            )
        missing = [k for k in MODES[mode] if k not in stats]
        if missing:
            raise ValueError(f"stats: statistics missing: {missing} (needed by mode={mode!r})")
        if action_dim is None:
            action_dim = torch.as_tensor(stats[MODES[mode][0]]).numel()
        return cls(action_dim, mode, stats, eps)

    def set_stats(self, stats: Mapping[str, torch.Tensor]) -> None:
        """Copy statistics into the buffers (names from ``STAT_KEYS``; unknown names are an
        error; names not given keep their value)."""
        unknown = sorted(set(stats) - set(STAT_KEYS))
        if unknown:
            raise ValueError(
                f"stats: unknown statistics {unknown}; expected names from {list(STAT_KEYS)}"
            )
        missing = [k for k in MODES[self.mode] if k not in stats and not self._has(k)]
        if missing:
            raise ValueError(f"stats: statistics missing: {missing} (needed by mode={self.mode!r})")
        values = {}
        for key, value in stats.items():
            v = torch.as_tensor(value, dtype=torch.float32)
            if v.shape != (self.action_dim,):
                raise ValueError(
                    f"stats[{key!r}]: dimension {tuple(v.shape)} differs from "
                    f"action_dim={self.action_dim}; expected shape ({self.action_dim},)"
                )
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"stats[{key!r}]: expected finite values, got {v.tolist()}")
            values[key] = v
        with torch.no_grad():
            for key, v in values.items():
                getattr(self, key).copy_(v)

    def _has(self, key: str) -> bool:
        return bool(torch.isfinite(getattr(self, key)).all())

    @property
    def fitted(self) -> bool:
        """Whether the statistics the mode needs are present (finite)."""
        return all(self._has(k) for k in MODES[self.mode])

    def _centre_scale(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        missing = [k for k in MODES[self.mode] if not self._has(k)]
        if missing:
            raise ValueError(
                f"statistics missing: {missing} (mode={self.mode!r}); fit the normalizer with "
                "ActionNormalizer.from_stats / set_stats or load a fitted state_dict"
            )
        if not isinstance(x, torch.Tensor) or x.dim() < 1 or x.shape[-1] != self.action_dim:
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x)
            raise ValueError(f"x: expected shape [..., action_dim={self.action_dim}], got {got}")
        lo, hi = (getattr(self, k).to(x.dtype) for k in MODES[self.mode])
        if self.mode == "mean_std":
            return lo, hi.clamp_min(self.eps)
        return (hi + lo) / 2, ((hi - lo) / 2).clamp_min(self.eps)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Dataset space -> normalized space, ``(x - centre) / scale``."""
        centre, scale = self._centre_scale(x)
        return (x - centre) / scale

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Normalized space -> dataset space, ``x * scale + centre``."""
        centre, scale = self._centre_scale(x)
        return x * scale + centre

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`normalize`."""
        return self.normalize(x)

    def extra_repr(self) -> str:
        return f"action_dim={self.action_dim}, mode={self.mode!r}, fitted={self.fitted}"
