"""The frame encoder: a stack of residual mixer layers over the tokens of one frame.

``x [N, S, D] -> z [N, D]``: every layer is pre-norm residual,

* a sequence-mixer layer (any ``build_mixer`` rule, e.g. ``"mamba2"``):
  ``h = h + Mixer(norm(h))``, run causally along the token axis from a zero state (the state is
  dropped: nothing is carried across frames), no FFN;
* a ``"bidirectional"`` layer: ``h = h + BidirectionalAttention(norm(h))``, then
  ``h = h + MLP(norm(h))``;

and the readout is ``z = norm(h[:, -1])``, the last position.

Padding: ``pad [N, S]`` (True = padding) must be a prefix of each row (left padding). The first
real token of each row gets ``reset=True`` in every mixer layer, which by the mixer contract makes
everything from there on exactly what a fresh state gives; attention masks padded keys. So the
real positions, and ``z``, do not depend on how much padding a row has.

Patterns (the paper's encoder ablation) at ``layers`` depth (6 in the paper): ``"hybrid"`` =
mamba2 x3, bidirectional, mamba2 x2; ``"transformer"`` = bidirectional x6; ``"ssm"`` = mamba2
x6 (:func:`resolve_pattern`). A tuple of rule names gives any other stack.

Examples:
    >>> import torch
    >>> enc = FrameEncoder(32, "hybrid", num_heads=4,
    ...                    mixer_options={"mamba2": {"d_state": 8, "head_dim": 16}})
    >>> enc.pattern
    ('mamba2', 'mamba2', 'mamba2', 'bidirectional', 'mamba2', 'mamba2')
    >>> x = torch.randn(2, 7, 32)
    >>> pad = torch.tensor([[True, True] + [False] * 5, [False] * 7])
    >>> z = enc(x, pad)
    >>> z.shape
    torch.Size([2, 32])
    >>> torch.allclose(enc(x[:1, 2:]), z[:1], atol=1e-5)  # padding changes nothing
    True
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from recat_rl.nn import build_mixer
from recat_rl.nn.attention import BidirectionalAttention
from recat_rl.ops._checks import check_shape

BIDIRECTIONAL = "bidirectional"
PATTERNS = ("hybrid", "transformer", "ssm")


def resolve_pattern(pattern: str | Sequence[str], layers: int = 6) -> tuple[str, ...]:
    """A named pattern at depth ``layers``, or a sequence of rule names (``layers`` unused).

    ``"hybrid"``: Mamba-2 layers with one bidirectional layer at index ``layers // 2`` (the
    paper's 6: mamba2 x3, bidirectional, mamba2 x2); ``"transformer"``: bidirectional only;
    ``"ssm"``: Mamba-2 only.

    Examples:
        >>> resolve_pattern("hybrid", layers=2)
        ('mamba2', 'bidirectional')
    """
    if isinstance(pattern, str):
        if pattern not in PATTERNS:
            raise ValueError(
                f"pattern: expected one of {list(PATTERNS)} or a sequence of rule names, "
                f"got {pattern!r}"
            )
        if not isinstance(layers, int) or layers < 1:
            raise ValueError(f"layers: expected a positive int, got {layers!r}")
        if pattern == "transformer":
            return (BIDIRECTIONAL,) * layers
        if pattern == "ssm":
            return ("mamba2",) * layers
        return tuple(BIDIRECTIONAL if i == layers // 2 else "mamba2" for i in range(layers))
    rules = tuple(pattern)
    if not rules or not all(isinstance(r, str) for r in rules):
        raise ValueError(f"pattern: expected a non-empty sequence of rule names, got {pattern!r}")
    return rules


class MixerLayer(nn.Module):
    """``h + Mixer(norm(h), reset=reset)``; the mixer's final state is dropped."""

    def __init__(self, rule: str, d_model: int, options: Mapping) -> None:
        super().__init__()
        self.norm = nn.RMSNorm(d_model)
        self.mixer = build_mixer(rule, d_model, **options)

    def forward(self, h: torch.Tensor, pad: torch.Tensor | None, reset: torch.Tensor | None):
        y, _ = self.mixer(self.norm(h), reset=reset)
        return h + y


class BidirectionalLayer(nn.Module):
    """``h + Attn(norm(h))`` with padded keys masked, then ``h + MLP(norm(h))``."""

    def __init__(self, d_model: int, num_heads: int, mlp_ratio: int) -> None:
        super().__init__()
        self.norm, self.norm_mlp = nn.RMSNorm(d_model), nn.RMSNorm(d_model)
        self.attn = BidirectionalAttention(d_model, num_heads=num_heads)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, mlp_ratio * d_model),
            nn.GELU(),
            nn.Linear(mlp_ratio * d_model, d_model),
        )

    def forward(self, h: torch.Tensor, pad: torch.Tensor | None, reset: torch.Tensor | None):
        h = h + self.attn(self.norm(h), key_padding_mask=pad)
        return h + self.mlp(self.norm_mlp(h))


class FrameEncoder(nn.Module):
    """Tokens of one frame ``[N, S, D]`` (+ left padding ``[N, S]``) -> readout ``[N, D]``.

    ``pattern`` and ``layers``: see :func:`resolve_pattern`; ``mixer_options`` maps a rule name
    to the options of its ``build_mixer`` call.
    """

    def __init__(
        self,
        d_model: int,
        pattern: str | Sequence[str] = "hybrid",
        *,
        layers: int = 6,
        num_heads: int = 8,
        mlp_ratio: int = 4,
        mixer_options: Mapping[str, Mapping] | None = None,
    ) -> None:
        super().__init__()
        self.d_model = d_model
        self.pattern = resolve_pattern(pattern, layers)
        options = dict(mixer_options or {})
        self.layers = nn.ModuleList(
            BidirectionalLayer(d_model, num_heads, mlp_ratio)
            if rule == BIDIRECTIONAL
            else MixerLayer(rule, d_model, options.get(rule, {}))
            for rule in self.pattern
        )
        self.norm = nn.RMSNorm(d_model)

    @staticmethod
    def reset_at_first_token(pad: torch.Tensor) -> torch.Tensor:
        """Check that ``pad`` is a prefix of each row; ``True`` at each row's first real token."""
        S = pad.shape[1]
        n_pad = pad.sum(dim=1, keepdim=True)
        pos = torch.arange(S, device=pad.device)
        if not torch.equal(pad, pos < n_pad):
            raise ValueError("pad: expected left padding (True only on a prefix of each row)")
        if bool((n_pad == S).any()):
            raise ValueError("pad: every row needs at least one real token")
        return pos == n_pad

    def forward(self, x: torch.Tensor, pad: torch.Tensor | None = None) -> torch.Tensor:
        check_shape("x", x, (None, None, self.d_model), ("N", "S", "D"))
        reset = None
        if pad is not None:
            check_shape("pad", pad, x.shape[:2], ("N", "S"))
            if pad.dtype != torch.bool:
                raise ValueError(f"pad: expected dtype torch.bool, got {pad.dtype}")
            reset = self.reset_at_first_token(pad)
        h = x
        for layer in self.layers:
            h = layer(h, pad, reset)
        return self.norm(h[:, -1])

    def extra_repr(self) -> str:
        return f"d_model={self.d_model}, pattern={self.pattern}"
