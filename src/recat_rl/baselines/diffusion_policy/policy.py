"""``DiffusionPolicy``: the paper's DP baseline (Chi et al. 2023) as a drop-in TorchRL policy.

Structure (a :class:`~tensordict.nn.TensorDictSequential`, the interface of
:class:`~recat_rl.modules.policy.ReCATPolicy`, so that imitation and evaluation take it as is):

1. ``encoder`` (:class:`DPObservationEncoder`): each camera image through its own ResNet-18-style
   encoder trained from scratch (:class:`recat_rl.baselines.diffusion_policy.resnet.ResNet18`, GroupNorm), the
   proprioception through an MLP, concatenated: ``z_t = [f_1(I_1), ..., f_c(I_c), g(s_t)]``
   (written to ``("recat", "z")``). The paper's DP is conditioned on the images and the
   proprioception only ("conditioned on the current right- and wrist-view images and
   proprioception"): the language instruction is not read.
2. DP-H only, ``history`` (:class:`~recat_rl.baselines.history.ShortHistory`): the features of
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

import dataclasses
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.modules import set_recurrent_mode

from recat_rl import keys
from recat_rl.baselines.diffusion_policy.config import DiffusionConfig, diffusion_preset
from recat_rl.baselines.diffusion_policy.decoder import DiffusionDecoder
from recat_rl.baselines.diffusion_policy.resnet import ResNet18
from recat_rl.baselines.history import ShortHistory
from recat_rl.modules.action_queue import ChunkedActionQueue
from recat_rl.modules.observations import camera_frames, proprio_frames
from recat_rl.modules.policy import ChunkedPolicy, chunk_targets, episode_targets, loss_steps
from recat_rl.nn.normalizer import MODES, ActionNormalizer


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
        return camera_frames(td, key, self.image_size, self.proprio[0].weight.dtype)

    def _state(self, td: TensorDictBase) -> torch.Tensor:
        dtype = self.proprio[0].weight.dtype
        return proprio_frames(td, self.in_keys[-1], self.state_dim, dtype)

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
    def from_config(
        cls,
        config: DiffusionConfig,
        *,
        action_dim: int = 8,
        cameras: Sequence[str] = ("side", "wrist"),
        state_dim: int = 8,
        history: bool | Mapping | None = None,
    ) -> DiffusionPolicy:
        """The DP of ``config`` (:class:`DiffusionConfig`). ``history``: DP-H, ``True`` (the
        paper's window: 8 frames at stride 10) or options of :class:`ShortHistory` (``window``,
        ``stride``); ``None`` / ``False``: DP."""
        encoder = DPObservationEncoder(
            cameras,
            state_dim,
            image_size=config.image_size,
            resnet={"width": config.resnet_width, "stem": config.resnet_stem},
            share_cameras=config.share_cameras,
            state_width=config.state_width,
        )
        hist = None
        if history is not None and history is not False:
            options = dict(history) if isinstance(history, Mapping) else {}
            hist = ShortHistory(encoder.out_dim, **options, in_key=encoder.out_keys[0])
        window = 1 if hist is None else hist.window
        decoder = DiffusionDecoder.from_config(
            config, action_dim=action_dim, cond_dim=encoder.out_dim * window
        )
        return cls(
            encoder,
            decoder,
            hist,
            execute=config.execute,
            num_steps=config.num_steps,
            decoder_steps=config.decoder_steps,
        )

    @classmethod
    def from_preset(
        cls,
        name: str = "small",
        *,
        action_dim: int = 8,
        cameras: Sequence[str] = ("side", "wrist"),
        state_dim: int = 8,
        history: bool | Mapping | None = None,
        **fields,
    ) -> DiffusionPolicy:
        """:meth:`from_config` of ``DIFFUSION_PRESETS[name]`` (``paper``: ResNet-18 width 64 per
        camera at 224 px, U-Net ``(256, 512, 1024)``; ``small``; ``tiny``) with any
        :class:`DiffusionConfig` field replaced by keyword."""
        config = dataclasses.replace(diffusion_preset(name), **fields)
        return cls.from_config(
            config, action_dim=action_dim, cameras=cameras, state_dim=state_dim, history=history
        )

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
        self._check_normalization()
        actions, is_init, valid = episode_targets(batch, self.decoder.action_dim)
        B, T = batch.shape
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
