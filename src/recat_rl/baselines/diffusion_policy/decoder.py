"""``DiffusionDecoder``: DDPM training and DDIM sampling of action chunks through ``diffusers``'
schedulers, with a FiLM-conditioned 1-D temporal U-Net denoiser (Chi et al.'s Diffusion Policy
head; the policy around it is :mod:`recat_rl.baselines.diffusion_policy.policy`).

Training noise and targets come from a ``DDPMScheduler`` (``T_train = 100`` steps,
``squaredcos_cap_v2`` betas, epsilon prediction): ``X_t = sqrt(abar_t) A + sqrt(1 - abar_t) eps``
(``add_noise``); the loss is ``|eps_theta(X_t, t; z) - eps|^2`` over the unpadded chunk steps.
Sampling runs ``DDIMScheduler.step`` (``eta = 0``) over ``num_steps`` of the training steps,
clipping the predicted clean chunk to ``[-1, 1]`` (``clip_sample``).

Examples:
    >>> import torch
    >>> dec = DiffusionDecoder.from_preset("tiny", action_dim=2, cond_dim=4)
    >>> g = torch.Generator().manual_seed(0)
    >>> dec.sample(torch.randn(3, 4), num_steps=2, generator=g).shape
    torch.Size([3, 16, 2])
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch import nn

from recat_rl.baselines.diffusion_policy.config import DiffusionConfig, diffusion_preset
from recat_rl.baselines.diffusion_policy.unet1d import ConditionalUnet1D
from recat_rl.nn import parameter_counts
from recat_rl.nn.decoder.flow_matching import flow_matching_loss
from recat_rl.ops._checks import check_shape

PREDICTIONS = ("epsilon", "sample")


class DiffusionDecoder(nn.Module):
    """DDPM loss and DDIM sampler of a normalized chunk ``[B, K, d_a]`` given ``z [B, cond_dim]``,
    with a :class:`~recat_rl.baselines.diffusion_policy.unet1d.ConditionalUnet1D` denoiser (see the module docstring).

    The sampling interface is :class:`~recat_rl.nn.decoder.transformer.FlowMatchingDecoder`'s
    (``horizon``, ``action_dim``, ``sample(z, m, num_steps, generator)``), which is what
    :class:`~recat_rl.modules.action_queue.ChunkedActionQueue` calls; ``num_steps`` counts DDIM steps. ``z`` is
    ``[B, cond_dim]`` or a window ``[B, n, D]`` with ``n * D = cond_dim``, flattened (DP-H). DP
    has no memory path: ``m`` must be ``None``.

    Args:
        action_dim: ``d_a``.
        cond_dim: width of ``z``.
        horizon: ``K``, a multiple of ``2^(len(dims) - 1)``.
        dims, kernel_size, num_groups, step_dim: the U-Net's.
        num_train_timesteps: ``T_train`` of the DDPM schedule.
        beta_schedule: ``diffusers``' beta schedule name.
        prediction_type: ``"epsilon"`` (the noise) or ``"sample"`` (the clean chunk).
        clip_sample: DDIM clips the predicted clean chunk to ``[-clip, clip]`` (``None``: no clip).
    """

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        horizon: int = 16,
        dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        num_groups: int = 8,
        step_dim: int = 256,
        *,
        num_train_timesteps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        prediction_type: str = "epsilon",
        clip_sample: float | None = 1.0,
    ) -> None:
        super().__init__()
        if prediction_type not in PREDICTIONS:
            raise ValueError(
                f"prediction_type: expected one of {list(PREDICTIONS)}, got {prediction_type!r}"
            )
        if not isinstance(num_train_timesteps, int) or num_train_timesteps < 2:
            raise ValueError(
                f"num_train_timesteps: expected an int >= 2, got {num_train_timesteps!r}"
            )
        if clip_sample is not None and not clip_sample > 0:
            raise ValueError(f"clip_sample: expected a positive bound or None, got {clip_sample!r}")
        self.unet = ConditionalUnet1D(action_dim, cond_dim, dims, kernel_size, num_groups, step_dim)
        if not isinstance(horizon, int) or horizon < 1 or horizon % self.unet.horizon_multiple:
            raise ValueError(
                f"horizon: expected a positive multiple of {self.unet.horizon_multiple} "
                f"(the U-Net halves K {len(self.unet.dims) - 1} times), got {horizon!r}"
            )
        self.action_dim, self.cond_dim, self.horizon = action_dim, cond_dim, horizon
        self.num_train_timesteps, self.prediction_type = num_train_timesteps, prediction_type
        self.clip_sample = clip_sample
        schedule = dict(
            num_train_timesteps=num_train_timesteps,
            beta_schedule=beta_schedule,
            prediction_type=prediction_type,
            clip_sample=clip_sample is not None,
            clip_sample_range=1.0 if clip_sample is None else float(clip_sample),
        )
        # imported here: diffusers takes ~1 s to import, and recat_rl.modules exports this class
        from diffusers import DDIMScheduler, DDPMScheduler

        self.train_scheduler = DDPMScheduler(**schedule)
        self.sample_scheduler = DDIMScheduler(**schedule)

    @classmethod
    def from_config(
        cls, config: DiffusionConfig, *, action_dim: int, cond_dim: int
    ) -> DiffusionDecoder:
        """The U-Net decoder of ``config`` (``horizon``, ``dims``, ``kernel_size``,
        ``num_groups``, ``step_dim``)."""
        return cls(
            action_dim,
            cond_dim,
            config.horizon,
            config.dims,
            config.kernel_size,
            config.num_groups,
            config.step_dim,
        )

    @classmethod
    def from_preset(
        cls, name: str, *, action_dim: int, cond_dim: int, **fields
    ) -> DiffusionDecoder:
        """:meth:`from_config` of ``DIFFUSION_PRESETS[name]`` with ``fields`` replaced."""
        config = dataclasses.replace(diffusion_preset(name), **fields)
        return cls.from_config(config, action_dim=action_dim, cond_dim=cond_dim)

    def _cond(self, z: torch.Tensor, m: torch.Tensor | None, batch: int | None) -> torch.Tensor:
        """Checked ``z`` as ``[B, cond_dim]`` (a window ``[B, n, D]`` flattened)."""
        if m is not None:
            raise ValueError("m: the Diffusion Policy has no memory path; expected None")
        if isinstance(z, torch.Tensor) and z.dim() == 3:
            z = z.flatten(1)
        check_shape("z", z, (batch, self.cond_dim), ("B", "cond_dim = n * D"))
        return z

    def _denoise(self, x: torch.Tensor, t: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.unet(x, t.to(x.dtype) / self.num_train_timesteps, z)

    def loss(
        self,
        actions: torch.Tensor,
        z: torch.Tensor,
        m: torch.Tensor | None = None,
        pad_mask: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """DDPM loss of normalized ``actions [B, K, d_a]`` given ``z [B, cond_dim]``.

        Draws, in this order from ``generator``: ``eps ~ N(0, I)`` of the chunk's shape and the
        steps ``t [B]`` uniform in ``{0 .. T_train - 1}``. ``pad_mask [B, K]`` (True = past the
        episode end): padded actions are replaced by 0 before noising and excluded from the
        mean; all-padded gives 0.
        """
        check_shape("actions", actions, (None, self.horizon, self.action_dim), ("B", "K", "d_a"))
        B = actions.shape[0]
        z = self._cond(z, m, B)
        if pad_mask is not None:
            check_shape("pad_mask", pad_mask, (B, self.horizon), ("B", "K"))
            if pad_mask.dtype != torch.bool:
                raise ValueError(f"pad_mask: expected dtype torch.bool, got {pad_mask.dtype}")
            actions = actions.masked_fill(pad_mask[..., None], 0.0)
        noise = torch.randn(
            actions.shape, generator=generator, device=actions.device, dtype=actions.dtype
        )
        t = torch.randint(
            self.num_train_timesteps, (B,), generator=generator, device=actions.device
        )
        noisy = self.train_scheduler.add_noise(actions, noise, t)
        target = noise if self.prediction_type == "epsilon" else actions
        pred = self._denoise(noisy, t, z)
        # the masked mean of |pred - target|^2 (flow_matching_loss with zero "noise")
        return flow_matching_loss(pred, torch.zeros_like(target), target, pad_mask)

    @torch.no_grad()
    def sample(
        self,
        z: torch.Tensor,
        m: torch.Tensor | None = None,
        num_steps: int = 10,
        generator: torch.Generator | None = None,
        *,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """A normalized chunk ``[B, K, d_a]``: ``num_steps`` DDIM steps (``eta = 0``) from noise
        drawn from ``generator`` (or the given ``noise [B, K, d_a]``), on the device and dtype of
        the parameters, without autograd."""
        if not isinstance(num_steps, int) or not 1 <= num_steps <= self.num_train_timesteps:
            raise ValueError(
                f"num_steps: expected an int in [1, T_train={self.num_train_timesteps}], "
                f"got {num_steps!r}"
            )
        z = self._cond(z, m, None)
        p = next(self.unet.parameters())
        shape = (z.shape[0], self.horizon, self.action_dim)
        x = noise
        if x is None:
            x = torch.randn(shape, generator=generator, device=p.device, dtype=p.dtype)
        check_shape("noise", x, shape, ("B", "K", "d_a"))
        z = z.to(p.dtype)
        scheduler = self.sample_scheduler
        scheduler.set_timesteps(num_steps, device=p.device)
        for t in scheduler.timesteps:
            eps = self._denoise(x, t.expand(x.shape[0]), z)
            x = scheduler.step(eps, int(t), x, eta=0.0).prev_sample
        return x

    def num_parameters(self) -> tuple[int, int]:
        """``(total, trainable)`` parameter counts."""
        return parameter_counts(self)

    def extra_repr(self) -> str:
        return (
            f"horizon={self.horizon}, T_train={self.num_train_timesteps}, "
            f"prediction_type={self.prediction_type!r}, clip_sample={self.clip_sample}"
        )
