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

Shared prefix (:meth:`FrameEncoder.encode_shared`): when many frames start with the same tokens
(the instruction of an episode), ``encode_shared(prefix [U, L, D], x [N, S, D], index [N])``
gives ``forward(cat(prefix[index], x), pad)`` while running every leading causal layer over each
distinct prefix once and continuing it over each frame's own tokens from the prefix's final state
(exact by the mixer contract: a scan split in two with its state carried is the same scan). A
final bidirectional layer is evaluated at the read-out position only: its keys and values cover
every token, its query, output projection and MLP only the last one.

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
import torch.nn.functional as F
from torch import nn

from recat_rl.nn import build_mixer
from recat_rl.nn.mixers.attention import BidirectionalAttention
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

    def forward_state(self, h: torch.Tensor, state=None, reset: torch.Tensor | None = None):
        """``(h + Mixer(norm(h), state, reset), final state)``: the layer as a resumable scan."""
        y, state = self.mixer(self.norm(h), state, reset)
        return h + y, state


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

    def _qkv(self, h: torch.Tensor) -> torch.Tensor:
        """``[n, S, D] -> [n, S, 3, heads, D / heads]``: the attention's projections of norm(h)."""
        return self.attn.qkv(self.norm(h)).unflatten(-1, (3, self.attn.num_heads, -1))

    def last(
        self,
        h_prefix: torch.Tensor,
        h: torch.Tensor,
        index: torch.Tensor,
        prefix_pad: torch.Tensor | None,
    ) -> torch.Tensor:
        """The layer's output at the last position of ``cat(h_prefix[index], h)`` only,
        ``[n, D]``: keys and values of every token (the prefix's once per distinct prefix), the
        query, output projection and MLP of the last token."""
        qkv_p, qkv = self._qkv(h_prefix)[index], self._qkv(h)
        q = qkv[:, -1:, 0].transpose(1, 2)  # [n, heads, 1, Dh]
        k, v = (torch.cat([qkv_p[:, :, i], qkv[:, :, i]], dim=1).transpose(1, 2) for i in (1, 2))
        mask = None
        if prefix_pad is not None:
            own = prefix_pad.new_zeros(h.shape[0], h.shape[1])
            mask = ~torch.cat([prefix_pad[index], own], dim=1)[:, None, None, :]
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        out = h[:, -1] + self.attn.out_proj(o.flatten(1))
        return out + self.mlp(self.norm_mlp(out))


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

    def encode_shared(
        self,
        prefix: torch.Tensor,
        x: torch.Tensor,
        index: torch.Tensor,
        prefix_pad: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``forward(cat(prefix[index], x, 1), cat(prefix_pad[index], no padding, 1))`` (up to
        float rounding), with the shared prefix computed once (see the module docstring).

        ``prefix [U, L, D]`` (left-padded by ``prefix_pad [U, L]``), ``x [N, S, D]`` (no
        padding), ``index [N]`` long in ``[0, U)``: the prefix of each row of ``x``.

        Examples:
            >>> import torch
            >>> enc = FrameEncoder(32, "hybrid", layers=2, num_heads=4,
            ...                    mixer_options={"mamba2": {"d_state": 8, "head_dim": 16}})
            >>> prefix, x = torch.randn(2, 4, 32), torch.randn(5, 3, 32)
            >>> pad = torch.tensor([[True] + [False] * 3, [False] * 4])
            >>> index = torch.tensor([0, 1, 1, 0, 1])
            >>> full = torch.cat([prefix[index], x], 1)
            >>> full_pad = torch.cat([pad[index], torch.zeros(5, 3, dtype=torch.bool)], 1)
            >>> torch.allclose(enc.encode_shared(prefix, x, index, pad), enc(full, full_pad),
            ...                atol=1e-5)
            True
        """
        check_shape("prefix", prefix, (None, None, self.d_model), ("U", "L", "D"))
        check_shape("x", x, (None, None, self.d_model), ("N", "S", "D"))
        check_shape("index", index, (x.shape[0],), ("N",))
        if index.dtype != torch.long:
            raise ValueError(f"index: expected dtype torch.long, got {index.dtype}")
        if index.numel() and not 0 <= int(index.min()) <= int(index.max()) < prefix.shape[0]:
            raise ValueError(f"index: expected values in [0, U={prefix.shape[0]})")
        reset = None
        if prefix_pad is not None:
            check_shape("prefix_pad", prefix_pad, prefix.shape[:2], ("U", "L"))
            if prefix_pad.dtype != torch.bool:
                raise ValueError(f"prefix_pad: expected dtype torch.bool, got {prefix_pad.dtype}")
            reset = self.reset_at_first_token(prefix_pad)
        layers = list(self.layers)
        h_p, h = prefix, x
        while layers and isinstance(layers[0], MixerLayer):  # causal: the prefix is shared
            layer = layers.pop(0)
            h_p, state = layer.forward_state(h_p, reset=reset)
            h, _ = layer.forward_state(h, state[index])
        if not layers:
            return self.norm(h[:, -1])
        if len(layers) == 1:  # the last layer is bidirectional: read out one position
            return self.norm(layers[0].last(h_p, h, index, prefix_pad))
        pad = None
        if prefix_pad is not None:
            own = prefix_pad.new_zeros(x.shape[0], x.shape[1])
            pad = torch.cat([prefix_pad[index], own], dim=1)
        h = torch.cat([h_p[index], h], dim=1)
        full_reset = None if pad is None else self.reset_at_first_token(pad)
        for layer in layers[:-1]:
            h = layer(h, pad, full_reset)
        if isinstance(layers[-1], BidirectionalLayer):
            L, rows = prefix.shape[1], torch.arange(h.shape[0], device=h.device)
            own_pad = None if pad is None else pad[:, :L]
            return self.norm(layers[-1].last(h[:, :L], h[:, L:], rows, own_pad))
        return self.norm(layers[-1](h, pad, full_reset)[:, -1])

    def extra_repr(self) -> str:
        return f"d_model={self.d_model}, pattern={self.pattern}"
