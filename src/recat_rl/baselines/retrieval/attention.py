"""Gated retrieval: cross-attention from the current feature into a store, and a binary gate.

In the style of Gated Memory Policy (Gao et al. 2026). For a query feature ``z [*, D]`` and a
store of ``C`` past features ``s_1..s_C [*, C, D]`` with validity ``valid [*, C]``:

    q = W_q LN(z),   k_j = W_k LN(s_j),   v_j = W_v LN(s_j)                  (H heads)
    r = W_o sum_j softmax_j(q . k_j / sqrt(D / H) | valid) v_j       (r = 0 if nothing valid)
    l = w_g . SiLU(W_h [LN(z); r]) + b_g                                    (gate logit)
    g = 1[l > 0]                                           (inference: a hard binary gate)
    g = h + sigma - stopgrad(sigma),  sigma = sigmoid((l + log u - log(1 - u)) / temperature),
        h = 1[sigma > 1/2],  u ~ U(0, 1)              (training: straight-through Gumbel-sigmoid)
    m = g * r

so the decoder receives either the retrieved vector or nothing (zeros). ``training`` of the
module picks the branch; the noise comes from torch's global generator.

Examples:
    >>> import torch
    >>> ret = GatedRetrieval(16, num_heads=2).eval()
    >>> z, store = torch.randn(3, 16), torch.randn(3, 5, 16)
    >>> valid = torch.tensor([[True] * 5, [True, False, False, False, False], [False] * 5])
    >>> m, g = ret(z, ret.keys_values(store), valid)
    >>> m.shape, g.shape, set(g.flatten().tolist()) <= {0.0, 1.0}
    (torch.Size([3, 16]), torch.Size([3, 1]), True)
    >>> bool(m[2].abs().sum() == 0)  # an empty store retrieves nothing
    True
"""

from __future__ import annotations

import torch
from torch import nn

from recat_rl.ops._checks import check_shape


class GatedRetrieval(nn.Module):
    """Cross-attention read of a feature store with a learned binary gate (module docstring).

    Args:
        width: ``D`` of the query, the stored features and the output.
        num_heads: ``H`` (must divide ``width``).
        temperature: of the training-time Gumbel-sigmoid.
    """

    def __init__(self, width: int, num_heads: int = 4, temperature: float = 1.0) -> None:
        super().__init__()
        if width % num_heads:
            raise ValueError(f"num_heads: expected a divisor of width={width}, got {num_heads}")
        if temperature <= 0:
            raise ValueError(f"temperature: expected > 0, got {temperature}")
        self.width, self.num_heads, self.temperature = width, num_heads, temperature
        self.q_norm, self.kv_norm = nn.LayerNorm(width), nn.LayerNorm(width)
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)
        self.gate = nn.Sequential(nn.Linear(2 * width, width), nn.SiLU(), nn.Linear(width, 1))

    def keys_values(self, store: torch.Tensor) -> torch.Tensor:
        """``[..., D] -> [..., 2D]``: ``[k; v]`` of stored features (project once, gather
        later)."""
        return self.kv(self.kv_norm(store))

    def forward(
        self, z: torch.Tensor, kv: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``z [*, D]``, ``kv [*, C, 2D]`` (from :meth:`keys_values`), ``valid [*, C]`` ->
        ``(m [*, D], g [*, 1])``."""
        D, H = self.width, self.num_heads
        lead = z.shape[:-1]
        check_shape("kv", kv, (*lead, None, 2 * D))
        check_shape("valid", valid, kv.shape[:-1])
        C = kv.shape[-2]
        q = self.q(self.q_norm(z)).reshape(-1, H, 1, D // H)
        k, v = kv.reshape(-1, C, 2, H, D // H).permute(2, 0, 3, 1, 4).unbind(0)
        logits = (q @ k.transpose(-1, -2)).squeeze(-2) / (D // H) ** 0.5  # [N, H, C]
        ok = valid.reshape(-1, 1, C)
        logits = logits.masked_fill(~ok, torch.finfo(logits.dtype).min)
        r = self.out((logits.softmax(-1).unsqueeze(-2) @ v).reshape(-1, D))
        r = r * ok.reshape(-1, C).any(-1, keepdim=True).to(r.dtype)  # nothing stored -> 0
        logit = self.gate(torch.cat([self.q_norm(z).reshape(-1, D), r], -1))
        if self.training:
            u = torch.rand_like(logit).clamp(1e-6, 1 - 1e-6)
            soft = torch.sigmoid((logit + u.log() - (-u).log1p()) / self.temperature)
            g = (soft > 0.5).to(soft.dtype) + (soft - soft.detach())  # exactly 0 or 1
        else:
            g = (logit > 0).to(logit.dtype)
        return (g * r).reshape(*lead, D), g.reshape(*lead, 1)

    def extra_repr(self) -> str:
        return f"width={self.width}, num_heads={self.num_heads}, temperature={self.temperature}"
