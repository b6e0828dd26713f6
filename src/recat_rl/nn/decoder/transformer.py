"""Flow-matching action decoder: a Transformer over the K action tokens of a chunk.

The velocity field ``v(X_tau, tau; z, m) -> [B, K, d_a]`` of the paper's "Observation and memory
conditioned Action Generation" (flow convention in :mod:`recat_rl.nn.decoder.flow_matching`):

- tokens: ``h_0 = W_in X_tau + P`` (input projection of the noisy chunk, learned positions ``P``);
- flow time: ``c = MLP(sinusoid(tau))`` with frequencies geometric in ``[1, 1000]`` rad per unit
  tau; it conditions every sub-layer of every block through adaLN-Zero:
  ``h <- h + g * f(LN(h) * (1 + s) + b)`` with ``[b, s, g] = W_mod SiLU(c)``, ``W_mod`` (weight
  and bias) initialised to zero, so every block starts as the identity;
- each block: self-attention over the action tokens, cross-attention to the current observation
  ``z``, cross-attention to the memory readout ``m`` (separate parameters), feed-forward (GELU,
  width ``ffn_mult * d_model``); then ``v = W_out (LN(h) * (1 + s) + b)`` with a zero-initialised
  final modulation;
- ``z [B, cond_dim]`` or ``[B, n_z, cond_dim]`` and ``m [B, memory_dim]`` or
  ``[B, n_m, memory_dim]`` are one token or several; each is layer-normed once before use.
  ``m_pad [B, n_m]`` (bool, True = padding; optional, keyword of :meth:`velocity`,
  :meth:`loss` and :meth:`sample`) is a key padding mask over the ``m`` tokens (e.g. the slots
  of a short-history window before the episode start): padded tokens get no attention weight and
  are left out of ``mean(m)``; every row needs one real token. Without it every token counts,
  exactly as before.

How ``m`` enters (``conditioning``, the paper's memory-to-action ablation):

- ``"cross_attention"`` (default): the ``m`` cross-attention in every block;
- ``"late_fusion"``: the ``m`` cross-attention only in the last two blocks;
- ``"adaln"``: no ``m`` cross-attention; ``c <- c + W_m mean(m)`` (tokens pooled), so the memory
  modulates the adaptive norms together with tau;
- ``"scale"``: no ``m`` cross-attention; the block's ``z`` cross-attention output ``y`` becomes
  ``y * (1 + W_s mean(m) + b_s)`` (a channel-wise, signed, unbounded scale; ``W_s, b_s`` start at
  zero, i.e. scale 1);
- ``"gate"``: no ``m`` cross-attention; ``y * sigmoid(W_g mean(m) + b_g)`` (a content gate in
  ``(0, 1)`` that can only attenuate the observation path; ``W_g, b_g`` start at zero, i.e. 1/2);
- ``"none"``: no memory path (the "without memory module" baseline); ``m`` may be omitted, and a
  given ``m`` is shape-checked and then ignored, so the decoder drops into the same policy.

``memory_dropout = p`` (any conditioning but ``"none"``): in :meth:`FlowMatchingDecoder.loss`,
while the module is in training mode, all of ``m`` (every token, after its layer norm) is
replaced by zeros for each sample independently with probability ``p``, so the decoder learns to
act also without the memory. :meth:`~FlowMatchingDecoder.velocity` and
:meth:`~FlowMatchingDecoder.sample` never drop.

Examples:
    >>> import torch
    >>> dec = FlowMatchingDecoder(8, d_model=128, cond_dim=128, num_heads=4)  # the small preset
    >>> z, m = torch.randn(2, 128), torch.randn(2, 3, 128)  # one z token, three m tokens
    >>> loss = dec.loss(torch.randn(2, 16, 8), z, m)
    >>> loss.shape, bool(loss > 0)
    (torch.Size([]), True)
    >>> g = torch.Generator().manual_seed(0)
    >>> dec.sample(z, m, num_steps=4, generator=g).shape
    torch.Size([2, 16, 8])
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from recat_rl.nn import parameter_counts
from recat_rl.nn.decoder.flow_matching import (
    TAU_DISTRIBUTIONS,
    euler_sample,
    flow_matching_loss,
    interpolate,
    sample_tau,
)
from recat_rl.ops._checks import check_shape

CONDITIONINGS = ("cross_attention", "late_fusion", "adaln", "scale", "gate", "none")
LATE_FUSION_BLOCKS = 2  # "late_fusion": m cross-attention in this many final blocks


class Attention(nn.Module):
    """Multi-head attention of queries ``x [B, K, d_model]`` over ``context [B, n, kv_dim]``."""

    def __init__(self, d_model: int, kv_dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(kv_dim, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def forward(
        self, x: torch.Tensor, context: torch.Tensor, pad: torch.Tensor | None = None
    ) -> torch.Tensor:
        B, K, D = x.shape
        H = self.num_heads
        q = self.q(x).view(B, K, H, D // H).transpose(1, 2)
        k, v = self.kv(context).view(B, context.shape[1], 2, H, D // H).unbind(2)
        mask = None if pad is None else ~pad[:, None, None, :]  # True = attend
        y = F.scaled_dot_product_attention(q, k.transpose(1, 2), v.transpose(1, 2), mask)
        return self.out(y.transpose(1, 2).reshape(B, K, D))


def _zero_linear(in_dim: int, out_dim: int) -> nn.Linear:
    layer = nn.Linear(in_dim, out_dim)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class DecoderBlock(nn.Module):
    """Self-attention, ``z`` cross-attention, optional memory path, feed-forward; adaLN-Zero.

    ``memory_path``: ``"cross_attention"`` (an ``m`` cross-attention sub-layer), ``"scale"`` or
    ``"gate"`` (``m`` modulates the ``z`` cross-attention output), or ``None``.
    """

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        cond_dim: int,
        memory_dim: int,
        memory_path: str | None,
        ffn_mult: int,
    ) -> None:
        super().__init__()
        self.memory_path = memory_path
        self.norm = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.self_attn = Attention(d_model, d_model, num_heads)
        self.z_attn = Attention(d_model, cond_dim, num_heads)
        self.m_attn = (
            Attention(d_model, memory_dim, num_heads) if memory_path == "cross_attention" else None
        )
        self.m_mod = _zero_linear(memory_dim, d_model) if memory_path in ("scale", "gate") else None
        self.ffn = nn.Sequential(
            nn.Linear(d_model, ffn_mult * d_model),
            nn.GELU(approximate="tanh"),
            nn.Linear(ffn_mult * d_model, d_model),
        )
        self.num_sublayers = 4 if self.m_attn is not None else 3
        # (shift, scale, gate) per sub-layer from the flow-time conditioning; zero at init
        self.modulation = nn.Sequential(
            nn.SiLU(), _zero_linear(d_model, 3 * self.num_sublayers * d_model)
        )

    def forward(
        self,
        x: torch.Tensor,
        c: torch.Tensor,
        z: torch.Tensor,
        m: torch.Tensor | None,
        m_pooled: torch.Tensor | None,
        m_pad: torch.Tensor | None = None,
    ) -> torch.Tensor:
        mods = self.modulation(c).unsqueeze(1).chunk(3 * self.num_sublayers, dim=-1)
        mods = iter(zip(mods[0::3], mods[1::3], mods[2::3], strict=True))

        def pre(h: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
            return self.norm(h) * (1 + scale) + shift

        shift, scale, gate = next(mods)
        h = pre(x, shift, scale)
        x = x + gate * self.self_attn(h, h)

        shift, scale, gate = next(mods)
        y = self.z_attn(pre(x, shift, scale), z)
        if self.memory_path == "scale":
            y = y * (1 + self.m_mod(m_pooled)).unsqueeze(1)
        elif self.memory_path == "gate":
            y = y * torch.sigmoid(self.m_mod(m_pooled)).unsqueeze(1)
        x = x + gate * y

        if self.m_attn is not None:
            shift, scale, gate = next(mods)
            x = x + gate * self.m_attn(pre(x, shift, scale), m, m_pad)

        shift, scale, gate = next(mods)
        return x + gate * self.ffn(pre(x, shift, scale))


class TauEmbedding(nn.Module):
    """``tau [B] -> [B, d_model]``: ``MLP([sin(w tau), cos(w tau)])``, ``w`` geometric in
    ``[1, 1000]``."""

    def __init__(self, d_model: int, freq_dim: int = 256) -> None:
        super().__init__()
        half = freq_dim // 2
        self.register_buffer(
            "freqs", torch.exp(torch.linspace(0.0, math.log(1000.0), half)), persistent=False
        )
        self.mlp = nn.Sequential(
            nn.Linear(2 * half, d_model), nn.SiLU(), nn.Linear(d_model, d_model)
        )

    def forward(self, tau: torch.Tensor) -> torch.Tensor:
        angle = tau[:, None] * self.freqs.to(tau.dtype)
        return self.mlp(torch.cat([angle.sin(), angle.cos()], dim=-1))


class FlowMatchingDecoder(nn.Module):
    """Velocity field, loss and sampler of an action chunk ``[B, K, d_a]`` (see the module
    docstring for the equations and the conditioning variants). The defaults are the paper's
    sizes; :class:`~recat_rl.modules.configuration.DecoderConfig` holds those of each preset.

    Actions are in normalized space throughout (normalize before :meth:`loss`, un-normalize what
    :meth:`sample` returns).

    Args:
        action_dim: ``d_a``.
        horizon: ``K``, action tokens per chunk.
        d_model: width of the action tokens.
        cond_dim: width of ``z``.
        num_blocks: Transformer blocks.
        num_heads: attention heads (must divide ``d_model``).
        conditioning: how ``m`` enters, one of ``CONDITIONINGS``.
        memory_dropout: probability of zeroing ``m`` per training sample in :meth:`loss`.
        tau_distribution: ``"uniform"`` or ``"beta"`` (see :func:`sample_tau`).
        memory_dim: width of ``m`` (default ``cond_dim``).
        ffn_mult: feed-forward width multiplier.
        tau_alpha, tau_beta: parameters of the ``"beta"`` tau distribution.
    """

    def __init__(
        self,
        action_dim: int,
        horizon: int = 16,
        d_model: int = 768,
        cond_dim: int = 768,
        num_blocks: int = 4,
        num_heads: int = 12,
        conditioning: str = "cross_attention",
        memory_dropout: float = 0.0,
        tau_distribution: str = "uniform",
        *,
        memory_dim: int | None = None,
        ffn_mult: int = 4,
        tau_alpha: float = 1.5,
        tau_beta: float = 1.0,
    ) -> None:
        super().__init__()
        if conditioning not in CONDITIONINGS:
            raise ValueError(
                f"conditioning: unknown variant {conditioning!r}; expected one of {list(CONDITIONINGS)}"
            )
        if tau_distribution not in TAU_DISTRIBUTIONS:
            raise ValueError(
                f"tau_distribution: unknown {tau_distribution!r}; expected one of "
                f"{list(TAU_DISTRIBUTIONS)}"
            )
        memory_dim = cond_dim if memory_dim is None else memory_dim
        for name, value in (
            ("action_dim", action_dim),
            ("horizon", horizon),
            ("d_model", d_model),
            ("cond_dim", cond_dim),
            ("memory_dim", memory_dim),
            ("num_blocks", num_blocks),
            ("num_heads", num_heads),
            ("ffn_mult", ffn_mult),
        ):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
        if d_model % num_heads:
            raise ValueError(f"num_heads: expected a divisor of d_model={d_model}, got {num_heads}")
        if not 0.0 <= memory_dropout <= 1.0:
            raise ValueError(
                f"memory_dropout: expected a probability in [0, 1], got {memory_dropout}"
            )
        if conditioning == "none" and memory_dropout > 0:
            raise ValueError(
                "memory_dropout: conditioning='none' has no memory path; expected 0.0, "
                f"got {memory_dropout}"
            )
        self.action_dim, self.horizon, self.d_model = action_dim, horizon, d_model
        self.cond_dim = cond_dim
        self.memory_dim = memory_dim
        self.conditioning, self.memory_dropout = conditioning, memory_dropout
        self.tau_distribution, self.tau_alpha, self.tau_beta = tau_distribution, tau_alpha, tau_beta

        self.input_proj = nn.Linear(action_dim, d_model)
        self.pos_emb = nn.Parameter(torch.randn(horizon, d_model) * 0.02)
        self.tau_emb = TauEmbedding(d_model)
        self.z_norm = nn.LayerNorm(cond_dim)
        uses_m = conditioning != "none"
        self.m_norm = nn.LayerNorm(self.memory_dim) if uses_m else None
        self.m_to_cond = nn.Linear(self.memory_dim, d_model) if conditioning == "adaln" else None
        self.blocks = nn.ModuleList(
            DecoderBlock(
                d_model,
                num_heads,
                cond_dim,
                self.memory_dim,
                self._memory_path(i, num_blocks),
                ffn_mult,
            )
            for i in range(num_blocks)
        )
        self.final_norm = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Sequential(nn.SiLU(), _zero_linear(d_model, 2 * d_model))
        self.output_proj = nn.Linear(d_model, action_dim)

    def _memory_path(self, index: int, num_blocks: int) -> str | None:
        if self.conditioning == "cross_attention":
            return "cross_attention"
        if self.conditioning == "late_fusion":
            return "cross_attention" if index >= num_blocks - LATE_FUSION_BLOCKS else None
        if self.conditioning in ("scale", "gate"):
            return self.conditioning
        return None  # "adaln" (through the norms) and "none"

    # ----------------------------------------------------------------------------- inputs
    def _tokens(
        self, name: str, t: torch.Tensor | None, batch: int | None, width: int
    ) -> torch.Tensor:
        """``[B, D]`` or ``[B, n, D]`` -> ``[B, n, D]``, checked (``batch=None``: any B)."""
        if not isinstance(t, torch.Tensor) or t.dim() not in (2, 3):
            got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            b = "B" if batch is None else f"B={batch}"
            raise ValueError(
                f"{name}: expected shape [{b}, {name}_dim={width}] or "
                f"[{b}, n, {name}_dim={width}], got {got}"
            )
        t = t.unsqueeze(1) if t.dim() == 2 else t
        check_shape(name, t, (batch, None, width), ("B", "n", f"{name}_dim"))
        if t.shape[1] < 1:
            raise ValueError(f"{name}: expected at least one token, got shape {tuple(t.shape)}")
        return t

    def _check_pad(self, m_pad: torch.Tensor | None, m: torch.Tensor | None) -> None:
        """``m_pad`` must be a bool ``[B, n_m]`` mask with one real token per row."""
        if m_pad is None:
            return
        if m is None:
            raise ValueError("m_pad: given without m")
        check_shape("m_pad", m_pad, m.shape[:2], ("B", "n_m"))
        if m_pad.dtype != torch.bool:
            raise ValueError(f"m_pad: expected dtype torch.bool, got {m_pad.dtype}")
        if bool(m_pad.all(dim=1).any()):
            raise ValueError("m_pad: every row needs at least one real (unpadded) m token")

    def _context(
        self, z: torch.Tensor, m: torch.Tensor | None, batch: int
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Checked, token-shaped, layer-normed ``(z, m)``; ``m`` is ``None`` for ``"none"``."""
        z = self.z_norm(self._tokens("z", z, batch, self.cond_dim))
        if m is None:
            if self.m_norm is not None:
                raise ValueError(
                    f"m: the memory readout [B, memory_dim={self.memory_dim}] is required with "
                    f"conditioning={self.conditioning!r} (only 'none' runs without it), got None"
                )
            return z, None
        m = self._tokens("m", m, batch, self.memory_dim)
        return z, (self.m_norm(m) if self.m_norm is not None else None)

    def _check_chunk(self, name: str, x: torch.Tensor) -> None:
        check_shape(name, x, (None, self.horizon, self.action_dim), ("B", "K", "d_a"))

    # ----------------------------------------------------------------------------- model
    def _velocity(
        self,
        x_tau: torch.Tensor,
        tau: torch.Tensor,
        z: torch.Tensor,
        m: torch.Tensor | None,
        m_pad: torch.Tensor | None = None,
    ) -> torch.Tensor:
        c = self.tau_emb(tau.to(x_tau.dtype))
        m_pooled = None
        if m is not None and m_pad is None:
            m_pooled = m.mean(dim=1)
        elif m is not None:
            real = (~m_pad).unsqueeze(-1).to(m.dtype)
            m_pooled = (m * real).sum(1) / real.sum(1)
        if self.m_to_cond is not None:
            c = c + self.m_to_cond(m_pooled)
        h = self.input_proj(x_tau) + self.pos_emb
        for block in self.blocks:
            h = block(h, c, z, m, m_pooled, m_pad)
        shift, scale = self.final_modulation(c).unsqueeze(1).chunk(2, dim=-1)
        return self.output_proj(self.final_norm(h) * (1 + scale) + shift)

    def velocity(
        self,
        x_tau: torch.Tensor,
        tau: torch.Tensor,
        z: torch.Tensor,
        m: torch.Tensor | None = None,
        *,
        m_pad: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``v(X_tau, tau; z, m)``: ``x_tau [B, K, d_a]``, ``tau [B]`` -> ``[B, K, d_a]``."""
        self._check_chunk("x_tau", x_tau)
        B = x_tau.shape[0]
        check_shape("tau", tau, (B,), ("B",))
        if not tau.is_floating_point():
            raise ValueError(f"tau: expected a floating-point tensor, got {tau.dtype}")
        z, m = self._context(z, m, B)
        self._check_pad(m_pad, m)
        return self._velocity(x_tau, tau, z, m, m_pad)

    def loss(
        self,
        actions: torch.Tensor,
        z: torch.Tensor,
        m: torch.Tensor | None = None,
        pad_mask: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        *,
        m_pad: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Flow-matching loss of normalized ``actions [B, K, d_a]`` given ``z`` and ``m``.

        Draws, in this order from ``generator``: ``noise ~ N(0, I)`` of the chunk's shape,
        ``tau [B]`` from ``tau_distribution``, and (training mode, ``memory_dropout > 0``) the
        per-sample memory-drop mask. ``pad_mask [B, K]`` bool marks steps past the episode end:
        their actions are replaced by 0 before interpolating (so their values, even NaN, cannot
        reach the loss through the attention either) and excluded from the mean (see
        :func:`~recat_rl.nn.decoder.flow_matching.flow_matching_loss`; all-padded gives 0).
        """
        self._check_chunk("actions", actions)
        B = actions.shape[0]
        if pad_mask is not None:
            check_shape("pad_mask", pad_mask, (B, self.horizon), ("B", "K"))
            if pad_mask.dtype != torch.bool:
                raise ValueError(f"pad_mask: expected dtype torch.bool, got {pad_mask.dtype}")
            actions = actions.masked_fill(pad_mask[..., None], 0.0)
        z, m = self._context(z, m, B)  # validate before drawing
        self._check_pad(m_pad, m)
        noise = torch.randn(
            actions.shape, generator=generator, device=actions.device, dtype=actions.dtype
        )
        tau = sample_tau(
            B,
            distribution=self.tau_distribution,
            alpha=self.tau_alpha,
            beta=self.tau_beta,
            generator=generator,
            device=actions.device,
            dtype=actions.dtype,
        )
        if m is not None and self.training and self.memory_dropout > 0:
            keep = torch.rand(B, generator=generator, device=m.device) >= self.memory_dropout
            m = m * keep[:, None, None].to(m.dtype)
        v = self._velocity(interpolate(noise, actions, tau), tau, z, m, m_pad)
        return flow_matching_loss(v, noise, actions, pad_mask)

    @torch.no_grad()
    def sample(
        self,
        z: torch.Tensor,
        m: torch.Tensor | None = None,
        num_steps: int = 4,
        generator: torch.Generator | None = None,
        *,
        m_pad: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """A normalized chunk ``[B, K, d_a]``: ``num_steps`` Euler steps of the flow from noise
        ``[B, K, d_a]`` drawn from ``generator`` (seed it for a reproducible rollout), on the
        device and dtype of the parameters, or from the given ``noise`` (then nothing is drawn).
        Runs without autograd."""
        if not isinstance(num_steps, int) or num_steps < 1:
            raise ValueError(f"num_steps: expected an int >= 1, got {num_steps!r}")
        z = self._tokens("z", z, None, self.cond_dim)
        B = z.shape[0]
        z, m = self._context(z, m, B)
        self._check_pad(m_pad, m)
        p = self.output_proj.weight
        shape = (B, self.horizon, self.action_dim)
        if noise is None:
            noise = torch.randn(shape, generator=generator, device=p.device, dtype=p.dtype)
        check_shape("noise", noise, shape, ("B", "K", "d_a"))
        return euler_sample(lambda x, tau: self._velocity(x, tau, z, m, m_pad), noise, num_steps)

    def num_parameters(self) -> tuple[int, int]:
        """``(total, trainable)`` parameter counts."""
        return parameter_counts(self)

    def extra_repr(self) -> str:
        return (
            f"action_dim={self.action_dim}, horizon={self.horizon}, d_model={self.d_model}, "
            f"conditioning={self.conditioning!r}, memory_dropout={self.memory_dropout}, "
            f"tau_distribution={self.tau_distribution!r}"
        )
