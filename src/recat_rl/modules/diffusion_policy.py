"""``DiffusionPolicy``: the paper's DP baseline (Chi et al. 2023) as a drop-in TorchRL policy.

Structure (a :class:`~tensordict.nn.TensorDictSequential`, the interface of
:class:`~recat_rl.modules.policy.ReCATPolicy`, so that imitation and evaluation take it as is):

1. ``encoder`` (:class:`DPObservationEncoder`): each camera image through its own ResNet-18-style
   encoder trained from scratch (:class:`recat_rl.nn.resnet.ResNet18`, GroupNorm), the
   proprioception through an MLP, concatenated: ``z_t = [f_1(I_1), ..., f_c(I_c), g(s_t)]``
   (written to ``("recat", "z")``). The paper's DP is conditioned on the images and the
   proprioception only ("conditioned on the current right- and wrist-view images and
   proprioception"): the language instruction is not read.
2. DP-H only, ``history`` (:class:`~recat_rl.modules.history.ShortHistory`): the features of
   the last ``W = 8`` frames at stride ``s = 10``, ``z_{t-(W-1)s}, ..., z_{t-s}, z_t`` (zeros for
   the slots before the episode start), kept as TorchRL recurrent state; the paper's DP-H
   ("the last eight observations (stride 10), encoded by a shared trainable ResNet-18"): every
   frame of the window goes through the same encoder as the current one, and the decoder is
   conditioned on the flattened window ``[B, W * D]``;
3. ``queue`` (:class:`~recat_rl.modules.action_queue.ChunkedActionQueue`, reused with
   ``m_key=None``): for the rows whose queue is empty the ``decoder`` (:class:`DiffusionDecoder`)
   samples a K-step chunk by DDIM from noise, conditioned on ``z_t`` (DP-H: on the window); the
   rows execute its first ``k`` actions (DP's ``n_action_steps = 8`` by default), one per
   control step.

Diffusion (``diffusers``' schedulers, not hand-written; Diffusion Policy's settings):
training noise and targets come from a ``DDPMScheduler`` (``T_train = 100`` steps,
``squaredcos_cap_v2`` betas, epsilon prediction): ``X_t = sqrt(abar_t) A + sqrt(1 - abar_t) eps``
(``add_noise``) and the loss is ``|eps_theta(X_t, t; z) - eps|^2`` averaged over the unpadded
chunk steps. Sampling runs ``DDIMScheduler.step`` (deterministic, ``eta = 0``) over
``num_steps = 10`` of the training steps, clipping the predicted clean chunk to ``[-1, 1]``
(``clip_sample``); the initial noise comes from the policy's seedable generator, so a seed fixes
a rollout. Because of that clip the actions must be normalized into ``[-1, 1]``: the policy's
normalizer defaults to ``"min_max"`` (DP's choice) and ``"mean_std"`` is refused while
``clip_sample`` is set.

Training (:meth:`DiffusionPolicy.loss`) takes the same ``[B, T]`` episode batches as ReCAT: the
chunks ``a_t .. a_{t+K-1}`` at ``decoder_steps`` random steps per row with the padding masks of
:func:`~recat_rl.modules.policy.chunk_targets`. DP encodes only the frames of those steps (a
chunk depends on its own frame only). DP-H encodes the frames that the windows of those steps
read (at most ``decoder_steps * W`` per row), puts zeros for the others (no window reads them)
and runs the history over each row in recurrent mode (one gather), so the gradient reaches the
encoder through every frame of each window, and the loss is what encoding every frame gives.

Deviations from Chi et al.: one observation frame (``n_obs_steps = 1``; the short history is the
DP-H extension), no random-crop augmentation.

Examples:
    >>> import torch
    >>> policy = DiffusionPolicy.from_preset("tiny", action_dim=8, cameras=("side",), state_dim=9)
    >>> policy.encoder is policy[0], policy.decoder is policy.queue.decoder
    (True, True)
    >>> policy.num_parameters()
    (1378880, 1378880)
    >>> dph = DiffusionPolicy.from_preset("tiny", cameras=("side",), state_dim=9, history=True)
    >>> dph.history.window, dph.history.stride, dph.decoder.cond_dim == 8 * dph.encoder.out_dim
    (8, 10, True)
    >>> g = torch.Generator().manual_seed(0)
    >>> policy.decoder.sample(torch.randn(2, policy.encoder.out_dim), generator=g).shape
    torch.Size([2, 16, 8])
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import set_recurrent_mode

from recat_rl import keys
from recat_rl.modules.action_queue import ChunkedActionQueue
from recat_rl.modules.history import ShortHistory
from recat_rl.modules.policy import ChunkedPolicy, chunk_targets, loss_steps
from recat_rl.nn import parameter_counts
from recat_rl.nn.flow_matching import flow_matching_loss
from recat_rl.nn.normalizer import MODES, ActionNormalizer
from recat_rl.nn.resnet import ResNet18
from recat_rl.nn.unet1d import ConditionalUnet1D
from recat_rl.ops._checks import check_shape

PREDICTIONS = ("epsilon", "sample")

# keyword arguments of DPObservationEncoder / DiffusionDecoder per preset
ENCODER_PRESETS: dict[str, dict] = {
    # ResNet-18 (width 64, ImageNet stem) per camera at 224 px, 512 features each
    "paper": dict(image_size=224, resnet={"width": 64, "stem": "imagenet"}, state_width=64),
    # same structure, CPU-sized: width 16, 3x3 stem for 64 px images
    "small": dict(image_size=64, resnet={"width": 16, "stem": "cifar"}, state_width=32),
    # tests and the CPU demo: width 8 at 32 px
    "tiny": dict(image_size=32, resnet={"width": 8, "stem": "cifar"}, state_width=16),
}
DECODER_PRESETS: dict[str, dict] = {
    "paper": dict(horizon=16, dims=(256, 512, 1024), kernel_size=5, num_groups=8, step_dim=256),
    "small": dict(horizon=16, dims=(64, 128, 256), kernel_size=5, num_groups=8, step_dim=64),
    "tiny": dict(horizon=16, dims=(32, 64, 128), kernel_size=5, num_groups=8, step_dim=32),
}


def _preset(presets: Mapping[str, dict], name: str) -> dict:
    if name not in presets:
        raise ValueError(f"name: unknown preset {name!r}; expected one of {sorted(presets)}")
    return dict(presets[name])


class DiffusionDecoder(nn.Module):
    """DDPM loss and DDIM sampler of a normalized chunk ``[B, K, d_a]`` given ``z [B, cond_dim]``,
    with a :class:`~recat_rl.nn.unet1d.ConditionalUnet1D` denoiser (see the module docstring).

    The sampling interface is :class:`~recat_rl.nn.decoder.FlowMatchingDecoder`'s
    (``horizon``, ``action_dim``, ``sample(z, m, num_steps, generator)``), which is what
    :class:`ChunkedActionQueue` calls; ``num_steps`` counts DDIM steps. ``z`` is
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
    def from_preset(
        cls, name: str, *, action_dim: int, cond_dim: int, **overrides
    ) -> DiffusionDecoder:
        """The ``paper``, ``small`` or ``tiny`` U-Net (``DECODER_PRESETS``), overridable."""
        return cls(action_dim, cond_dim, **{**_preset(DECODER_PRESETS, name), **overrides})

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
    ) -> torch.Tensor:
        """A normalized chunk ``[B, K, d_a]``: ``num_steps`` DDIM steps (``eta = 0``) from noise
        drawn from ``generator``, on the device and dtype of the parameters, without autograd."""
        if not isinstance(num_steps, int) or not 1 <= num_steps <= self.num_train_timesteps:
            raise ValueError(
                f"num_steps: expected an int in [1, T_train={self.num_train_timesteps}], "
                f"got {num_steps!r}"
            )
        z = self._cond(z, m, None)
        p = next(self.unet.parameters())
        x = torch.randn(
            z.shape[0],
            self.horizon,
            self.action_dim,
            generator=generator,
            device=p.device,
            dtype=p.dtype,
        )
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


class DPObservationEncoder(TensorDictModuleBase):
    """Cameras and proprioception of each frame -> ``z = [f_1(I_1), ..., f_c(I_c), g(s)]``.

    ``f_i``: a :class:`ResNet18` per camera (one shared by all with ``share_cameras=True``) on
    the image as float in ``[0, 1]``; ``g``: ``Linear -> Mish -> Linear`` of width
    ``state_width``. ``in_keys``: one image key per camera, then the state key; ``out_keys``:
    ``[keys.Z]``. A ``[*B]`` tensordict is folded into ``prod(B)`` frames.

    Bad input raises ``ValueError`` naming the key: a missing camera, an image not
    ``[*B, 3, image_size, image_size]`` uint8 (or float in ``[0, 1]``), a state not
    ``[*B, state_dim]`` float.
    """

    def __init__(
        self,
        cameras: Sequence[str] = ("side", "wrist"),
        state_dim: int = 8,
        *,
        image_size: int = 224,
        resnet: Mapping | None = None,
        share_cameras: bool = False,
        state_width: int = 64,
        in_keys: Sequence | None = None,
        out_keys: Sequence | None = None,
    ) -> None:
        super().__init__()
        cams = tuple(cameras)
        if not cams or len(set(cams)) != len(cams):
            raise ValueError(f"cameras: expected distinct camera names, got {cams!r}")
        for name, value in (
            ("state_dim", state_dim),
            ("image_size", image_size),
            ("state_width", state_width),
        ):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
        self.cameras, self.state_dim, self.image_size = cams, state_dim, image_size
        self.share_cameras = share_cameras
        n_nets = 1 if share_cameras else len(cams)
        self.vision = nn.ModuleList(ResNet18(**dict(resnet or {})) for _ in range(n_nets))
        self.proprio = nn.Sequential(
            nn.Linear(state_dim, state_width), nn.Mish(), nn.Linear(state_width, state_width)
        )
        self.out_dim = len(cams) * self.vision[0].out_dim + state_width
        if in_keys is None:
            in_keys = [*(keys.image(c) for c in cams), keys.STATE]
        if len(in_keys) != len(cams) + 1:
            raise ValueError(
                f"in_keys: expected {len(cams) + 1} keys (one image per camera, then the state), "
                f"got {list(in_keys)}"
            )
        out_keys = [keys.Z] if out_keys is None else out_keys
        if len(out_keys) != 1:
            raise ValueError(f"out_keys: expected one key (the feature), got {list(out_keys)}")
        self.in_keys, self.out_keys = list(in_keys), list(out_keys)

    def _image(self, td: TensorDictBase, key) -> torch.Tensor:
        bs, size = tuple(td.batch_size), self.image_size
        expected = f"[*B={list(bs)}, 3, {size}, {size}] uint8, or float in [0, 1]"
        img = td.get(key, None)
        if not isinstance(img, torch.Tensor) or tuple(img.shape) != (*bs, 3, size, size):
            got = tuple(img.shape) if isinstance(img, torch.Tensor) else img
            raise ValueError(f"{key}: expected a camera image of shape {expected}, got {got}")
        dtype = self.proprio[0].weight.dtype
        if img.dtype == torch.uint8:
            img = img.to(dtype) / 255
        elif not img.is_floating_point() or not bool(((img >= 0) & (img <= 1)).all()):
            raise ValueError(f"{key}: expected {expected}, got {img.dtype} values outside it")
        return img.reshape(-1, 3, size, size).to(dtype)

    def _state(self, td: TensorDictBase) -> torch.Tensor:
        key, bs, d = self.in_keys[-1], tuple(td.batch_size), self.state_dim
        state = td.get(key, None)
        if (
            not isinstance(state, torch.Tensor)
            or tuple(state.shape) != (*bs, d)
            or not state.is_floating_point()
        ):
            got = (state.dtype, tuple(state.shape)) if isinstance(state, torch.Tensor) else state
            raise ValueError(
                f"{key}: expected proprioception of shape [*B={list(bs)}, state_dim={d}] float, "
                f"got {got}"
            )
        return state.reshape(-1, d).to(self.proprio[0].weight.dtype)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        bs = tuple(tensordict.batch_size)
        if tensordict.batch_size.numel() == 0:
            raise ValueError(f"tensordict: expected at least one frame, got batch_size {list(bs)}")
        feats = [
            self.vision[0 if self.share_cameras else i](self._image(tensordict, key))
            for i, key in enumerate(self.in_keys[:-1])
        ]
        z = torch.cat([*feats, self.proprio(self._state(tensordict))], dim=-1)
        tensordict.set(self.out_keys[0], z.reshape(*bs, self.out_dim))
        return tensordict


class DiffusionPolicy(ChunkedPolicy):
    """The DP baseline: :class:`DPObservationEncoder` and a :class:`ChunkedActionQueue` over a
    :class:`DiffusionDecoder` (see the module docstring). Same interface as ``ReCATPolicy``:
    ``loss(batch, generator)``, ``set_normalization``, ``normalizer``, ``seed``,
    ``make_tensordict_primer``, ``num_parameters``, ``summary``.

    Args:
        encoder: the observation encoder (its ``out_dim`` is the decoder's ``cond_dim``, times
            the window with a history).
        decoder: the diffusion decoder.
        history: the DP-H window over the encoder's features (``None``: DP).
        normalizer: action statistics (default: unfitted, ``"min_max"``).
        execute: k, actions executed per chunk before replanning.
        num_steps: DDIM steps per sampled chunk.
        decoder_steps: chunks per episode row in each loss (``None``: every step).
    """

    def __init__(
        self,
        encoder: DPObservationEncoder,
        decoder: DiffusionDecoder,
        history: ShortHistory | None = None,
        normalizer: ActionNormalizer | None = None,
        *,
        execute: int = 8,
        num_steps: int = 10,
        decoder_steps: int | None = 16,
    ) -> None:
        window = 1 if history is None else history.window
        if history is not None and history.width != encoder.out_dim:
            raise ValueError(
                f"history: width={history.width} differs from the encoder's out_dim={encoder.out_dim}"
            )
        if encoder.out_dim * window != decoder.cond_dim:
            raise ValueError(
                f"decoder: cond_dim={decoder.cond_dim} differs from the encoder's "
                f"out_dim={encoder.out_dim} x window={window}"
            )
        if decoder_steps is not None and (not isinstance(decoder_steps, int) or decoder_steps < 1):
            raise ValueError(f"decoder_steps: expected an int >= 1 or None, got {decoder_steps!r}")
        normalizer = normalizer or ActionNormalizer(decoder.action_dim, mode="min_max")
        queue = ChunkedActionQueue(
            decoder,
            normalizer,
            execute=execute,
            num_steps=num_steps,
            z_key=encoder.out_keys[0] if history is None else history.out_key,
            m_key=None,
        )
        super().__init__(*[m for m in (encoder, history, queue) if m is not None])
        self.encoder, self.history, self.queue = encoder, history, queue
        self.decoder_steps = decoder_steps

    @classmethod
    def from_preset(
        cls,
        name: str = "small",
        *,
        action_dim: int = 8,
        cameras: Sequence[str] = ("side", "wrist"),
        state_dim: int = 8,
        history: bool | Mapping | None = None,
        encoder_options: Mapping | None = None,
        decoder_options: Mapping | None = None,
        **policy_options,
    ) -> DiffusionPolicy:
        """The ``paper`` (ResNet-18 width 64 per camera at 224 px, U-Net ``(256, 512, 1024)``),
        ``small`` or ``tiny`` DP (``ENCODER_PRESETS`` / ``DECODER_PRESETS``), any part
        overridden by ``encoder_options`` / ``decoder_options``; ``policy_options`` go to the
        constructor. ``history``: DP-H, ``True`` (the paper's window: 8 frames at stride 10) or
        options of :class:`ShortHistory` (``window``, ``stride``); ``None`` / ``False``: DP."""
        enc = {**_preset(ENCODER_PRESETS, name), **dict(encoder_options or {})}
        encoder = DPObservationEncoder(cameras, state_dim, **enc)
        hist = None
        if history is not None and history is not False:
            options = dict(history) if isinstance(history, Mapping) else {}
            hist = ShortHistory(encoder.out_dim, **options, in_key=encoder.out_keys[0])
        window = 1 if hist is None else hist.window
        decoder = DiffusionDecoder.from_preset(
            name,
            action_dim=action_dim,
            cond_dim=encoder.out_dim * window,
            **dict(decoder_options or {}),
        )
        return cls(encoder, decoder, hist, **policy_options)

    def summary(self) -> str:
        """One line: parts, widths and parameter counts."""
        total, trainable = self.num_parameters()
        net = self.encoder.vision[0]
        hist = "none" if self.history is None else f"{self.history.window}@{self.history.stride}"
        return (
            f"DiffusionPolicy(cameras={len(self.encoder.cameras)} x ResNet18(width={net.width}), "
            f"z={self.encoder.out_dim}, unet={self.decoder.unet.dims}, K={self.decoder.horizon}, "
            f"k={self.queue.execute}, DDIM steps={self.queue.num_steps}, history={hist}): "
            f"{total / 1e6:.2f}M params, {trainable / 1e6:.2f}M trainable"
        )

    def _check_normalization(self, mode: str | None = None) -> None:
        """``mode`` (default: the normalizer's) must map actions into DDIM's clip range."""
        clip, mode = self.decoder.clip_sample, mode or self.normalizer.mode
        if clip is not None and mode == "mean_std":
            raise ValueError(
                f"normalizer: mode 'mean_std' does not map actions into [-{clip}, {clip}], where "
                "DDIM clips its samples; expected 'min_max' or 'quantile' (or a decoder with "
                "clip_sample=None)"
            )

    def set_normalization(self, stats: Mapping[str, torch.Tensor], mode: str | None = None) -> None:
        """Load action statistics (``min``/``max`` or ``q01``/``q99``; ``mean``/``std`` only
        without ``clip_sample``); a dimension other than ``action_dim`` is an error, and a
        refused call leaves the normalizer as it was."""
        if mode is not None and mode not in MODES:
            raise ValueError(f"mode: expected one of {list(MODES)}, got {mode!r}")
        self._check_normalization(mode)
        previous = self.normalizer.mode
        self.normalizer.mode = mode or previous
        try:
            self.normalizer.set_stats(dict(stats))
        except ValueError:
            self.normalizer.mode = previous
            raise

    def _encode(self, batch: TensorDictBase, flat: torch.Tensor) -> torch.Tensor:
        """Features ``[n, D]`` of the frames ``flat`` (indices into the flattened ``[B * T]``)."""
        frames = batch.select(*self.encoder.in_keys).reshape(-1)[flat]
        return self.encoder(frames).get(self.encoder.out_keys[0])

    def loss(self, batch: TensorDictBase, generator: torch.Generator | None = None) -> torch.Tensor:
        """DDPM loss on a ``[B, T]`` batch of episodes (see the module docstring).

        Needs the encoder's keys, ``"action" [B, T, d_a]`` and ``"is_init"``; an optional
        ``("collector", "mask")`` / ``"mask"`` marks valid steps.
        """
        if batch.ndim != 2:
            raise ValueError(
                f"batch: expected a [B, T] tensordict of episodes, got shape {list(batch.shape)}"
            )
        self._check_normalization()
        B, T = batch.shape
        actions = batch.get(keys.ACTION)
        d = self.decoder.action_dim
        if actions.shape != (B, T, d):
            raise ValueError(
                f"{keys.ACTION!r}: expected shape {[B, T, d]}, got {list(actions.shape)}"
            )
        is_init = batch.get(keys.IS_INIT).reshape(B, T)
        valid = batch.get(("collector", "mask"), batch.get("mask", None))
        chunks, pad = chunk_targets(actions, is_init, self.decoder.horizon, valid)
        steps = loss_steps(B, T, self.decoder_steps, valid, generator, actions.device)
        rows = torch.arange(B, device=actions.device).unsqueeze(-1)
        if self.history is None:  # encode the frames of the sampled steps only
            z = self._encode(batch, (rows * T + steps).flatten())
        else:  # the frames the windows read, then each row's windows in one recurrent pass
            h = self.history
            lags = torch.arange(h.window, device=steps.device) * h.stride
            read = torch.zeros(B, T, dtype=torch.bool, device=steps.device)
            read[rows.unsqueeze(-1), (steps.unsqueeze(-1) - lags).clamp_min(0)] = True
            flat = read.flatten().nonzero().squeeze(-1)
            feats = self._encode(batch, flat)
            td = batch.select(keys.IS_INIT, *h.state_keys(), strict=False)
            td.set(
                h.in_key,
                feats.new_zeros(B * T, feats.shape[-1]).index_copy(0, flat, feats).view(B, T, -1),
            )
            with set_recurrent_mode(True):
                h(td)
            z = td.get(h.out_key)[rows, steps].flatten(0, 1)
        target = self.normalizer.normalize(chunks[rows, steps].flatten(0, 1))
        return self.decoder.loss(
            target, z, pad_mask=pad[rows, steps].flatten(0, 1), generator=generator
        )
