"""The instruction-conditioned observation encoder: cameras + proprioception + instruction -> ``z_t``.

Per frame (the paper's "Current-Observation Encoding"):

1. every camera image goes through the vision backbone to a patch grid ``P [G*G, C_v]`` (one
   backbone shared by the cameras);
2. the instruction goes through the text backbone to tokens, projected to width ``D``:
   ``L [n_l, D]``; ``l_bar`` is their mean;
3. each grid is compressed to ``n_global + (G / w)^2`` tokens by FiLM(``l_bar``)-modulated global
   and local window queries (:class:`recat_rl.nn.encoder.compressor.TokenCompressor`), plus a learned
   per-camera embedding;
4. the frame encoder (:class:`recat_rl.nn.encoder.frame_encoder.FrameEncoder`, hybrid Mamba-2 /
   bidirectional attention by default) runs over
   ``[instruction tokens, camera 1 tokens, ..., camera k tokens, proprio token]`` and reads out
   the last position, the proprioception token ``MLP(state)``: ``z_t = norm(h[-1])``.

Layout: the instruction tokens come first and are left-padded to the longest instruction of the
batch; the frame encoder resets its mixers at each row's first real token and masks padded keys,
so ``z_t`` of a frame does not depend on the other instructions in the batch. The proprioception
token is last so that the causal mixers read it out after every other token.

Batches: a ``[*B]`` or ``[*B, T]`` tensordict is folded into ``prod(batch_size)`` frames and
encoded in one pass; nothing is carried from one frame to the next. The instruction tokens are
the same for every frame of an instruction, so the frame encoder runs them once per distinct
instruction (:meth:`~recat_rl.nn.encoder.frame_encoder.FrameEncoder.encode_shared`, exact).

Backbones: built-in ones by default (trainable); pretrained ones from a local folder when
``EncoderConfig.vision_backbone`` / ``.text_backbone`` name one (frozen and LoRA-adapted by default, rank 16 / 8).
Frozen backbones (with or without LoRA) always run in eval mode, so their dropout is off.

Instruction cache: the text backbone's output is cached per distinct instruction (LRU,
``text_cache_size`` entries) whenever that output needs no gradient, i.e. when the backbone has
no trainable parameter (frozen, no LoRA), or when gradients are disabled and the backbone is in
eval mode (rollouts of a model with a trainable text path). Entries are tagged with the storage
and version counter of every text-backbone parameter; an optimizer step, ``load_state_dict`` or
``.to()`` changes them and empties the cache. With trainable text parameters and gradients
enabled the features are recomputed every call (once per distinct instruction in the batch), so
gradients reach the LoRA / backbone weights.

Without cameras (``cameras=()``, e.g. ManiSkill state observations) the frame is the
instruction tokens and the proprioception token; no vision backbone is built.

Bad input raises ``ValueError`` naming the key: a missing camera, an image not
``[*B, 3, H, W]`` uint8 or float in ``[0, 1]``, a state not ``[*B, state_dim]`` or not finite,
an empty instruction or one over ``max_instruction_length`` tokens (unless
``truncate_instruction=True``: then its first ``max_instruction_length`` tokens are kept; for T5
that drops the closing ``</s>``).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> enc = ObservationEncoder.from_preset("small", cameras=("side",), state_dim=4)
    >>> td = TensorDict({
    ...     ("observation", "image", "side"): torch.randint(0, 256, (2, 3, 3, 64, 64),
    ...                                                      dtype=torch.uint8),
    ...     ("observation", "state"): torch.randn(2, 3, 4),
    ...     "language_instruction": "pick up the red cube",
    ... }, batch_size=[2, 3])
    >>> enc(td)["recat", "z"].shape
    torch.Size([2, 3, 128])
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections import OrderedDict
from collections.abc import Sequence

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torch.nn.utils.rnn import pad_sequence

from recat_rl import keys
from recat_rl.modules.configuration import PRESETS, EncoderConfig, preset_fields
from recat_rl.modules.observations import camera_frames, proprio_frames
from recat_rl.nn.encoder.backbones import (
    ByteTextEncoder,
    ConvPatchVision,
    PretrainedText,
    PretrainedVision,
)
from recat_rl.nn.encoder.compressor import TokenCompressor
from recat_rl.nn.encoder.frame_encoder import FrameEncoder
from recat_rl.nn.encoder.lora import add_lora, freeze


def pool_tokens(features: torch.Tensor, stride: int) -> torch.Tensor:
    """Average ``[L, C]`` features over windows of ``stride`` steps -> ``[ceil(L / stride), C]``
    (the last window averages the steps it has).

    Examples:
        >>> pool_tokens(torch.arange(5.).view(5, 1), 2).flatten().tolist()
        [0.5, 2.5, 4.0]
    """
    if stride == 1:
        return features
    L = features.shape[0]
    n = -(-L // stride)
    padded = nn.functional.pad(features, (0, 0, 0, n * stride - L))
    counts = torch.full((n, 1), float(stride), dtype=features.dtype, device=features.device)
    counts[-1] = L - (n - 1) * stride
    return padded.view(n, stride, -1).sum(1) / counts


def _adapt(backbone: nn.Module, frozen: bool, rank: int) -> nn.Module:
    if frozen:
        return add_lora(backbone, backbone.lora_targets, rank) if rank > 0 else freeze(backbone)
    return backbone


def _trainable(module: nn.Module) -> bool:
    return any(p.requires_grad for p in module.parameters())


def _flatten(value, depth: int) -> list:
    """Nested lists of depth ``depth`` (as ``NonTensorStack.tolist()`` gives) -> flat list."""
    if depth == 0:
        return [value]
    if not isinstance(value, (list, tuple)):
        return [value]  # malformed: the caller's length check reports it
    return [x for v in value for x in _flatten(v, depth - 1)]


class ObservationEncoder(TensorDictModuleBase):
    """Cameras, proprioception and instruction of each frame -> ``z`` ``[*B, width]``.

    ``in_keys``: one image key per camera (in ``cameras`` order), then the state key,
    then the instruction key (defaults from :mod:`recat_rl.keys`); ``out_keys``: ``[keys.Z]``.
    ``vision`` / ``text``: backbone objects following the protocols of
    :mod:`recat_rl.nn.encoder.backbones`, used in place of the configured ones (frozen only where
    ``config.freeze_*`` is True). See the module docstring for the architecture, the cache and
    the input checks.
    """

    def __init__(
        self,
        config: EncoderConfig = PRESETS["paper"].encoder,
        *,
        cameras: Sequence[str] = ("side", "wrist"),
        state_dim: int = 8,
        vision: nn.Module | None = None,
        text: nn.Module | None = None,
        in_keys: Sequence | None = None,
        out_keys: Sequence | None = None,
    ) -> None:
        super().__init__()
        unset = [n for n in preset_fields(EncoderConfig) if getattr(config, n) is None]
        if unset:
            raise ValueError(
                f"config: {unset} unset; expected a resolved EncoderConfig (a PolicyConfig's "
                "encoder, or PRESETS[name].encoder)"
            )
        cams = tuple(cameras)
        if len(set(cams)) != len(cams):
            raise ValueError(f"cameras: expected distinct camera names, got {cams!r}")
        if isinstance(state_dim, bool) or not isinstance(state_dim, int) or state_dim < 1:
            raise ValueError(f"state_dim: expected a positive int, got {state_dim!r}")
        self.state_dim = state_dim
        self.config, self.cameras, self.out_dim = config, cams, config.width
        D = config.width
        if not cams:  # state and instruction only (e.g. ManiSkill state observations)
            vision = None
        elif vision is None:
            vision = (
                PretrainedVision(config.vision_backbone)
                if config.vision_backbone is not None
                else ConvPatchVision(config.image_size, config.grid, config.vision_width or D)
            )
        if text is None:
            text = (
                PretrainedText(config.text_backbone)
                if config.text_backbone is not None
                else ByteTextEncoder(
                    config.text_width or D,
                    config.text_layers,
                    config.text_heads,
                    config.max_instruction_length,
                )
            )
        self.vision_frozen = (
            config.vision_backbone is not None
            if config.freeze_vision is None
            else config.freeze_vision
        )
        self.text_frozen = (
            config.text_backbone is not None if config.freeze_text is None else config.freeze_text
        )
        self.text = _adapt(text, self.text_frozen, config.text_lora_rank)
        self.vision = self.compressor = None
        self.image_size = config.image_size
        if cams:
            self.vision = _adapt(vision, self.vision_frozen, config.vision_lora_rank)
            self.image_size = self.vision.image_size
            self.compressor = TokenCompressor(
                D,
                self.vision.grid,
                config.num_global,
                config.window,
                cond_dim=D,
                in_dim=self.vision.out_dim,
                num_heads=config.num_heads,
            )
        self.text_proj = nn.Sequential(
            nn.LayerNorm(self.text.out_dim), nn.Linear(self.text.out_dim, D)
        )
        self.text_type = nn.Parameter(torch.randn(D) * 0.02)
        self.camera_embed = nn.Parameter(torch.randn(len(cams), 1, D) * 0.02)
        self.proprio = nn.Sequential(nn.Linear(state_dim, D), nn.GELU(), nn.Linear(D, D))
        self.frame_encoder = FrameEncoder(
            D,
            config.pattern,
            layers=config.frame_layers,
            num_heads=config.num_heads,
            mixer_options=config.mixer_options,
        )
        if in_keys is None:
            in_keys = [*(keys.image(c) for c in cams), keys.STATE, keys.INSTRUCTION]
        if len(in_keys) != len(cams) + 2:
            raise ValueError(
                f"in_keys: expected {len(cams) + 2} keys (one image per camera, state, "
                f"instruction), got {list(in_keys)}"
            )
        out_keys = [keys.Z] if out_keys is None else out_keys
        if len(out_keys) != 1:
            raise ValueError(f"out_keys: expected one key (z), got {list(out_keys)}")
        self.in_keys, self.out_keys = list(in_keys), list(out_keys)
        self._cache: OrderedDict[str, torch.Tensor] = OrderedDict()
        self._cache_tag: tuple | None = None
        self.train()

    @classmethod
    def from_preset(
        cls,
        name: str,
        *,
        cameras: Sequence[str] = ("side", "wrist"),
        state_dim: int = 8,
        in_keys: Sequence | None = None,
        out_keys: Sequence | None = None,
        **fields,
    ) -> ObservationEncoder:
        """The encoder of ``PRESETS[name]`` with any :class:`EncoderConfig` field set by
        keyword, e.g. ``vision_backbone="/models/siglip", text_backbone="/models/t5"``."""
        config = dataclasses.replace(PRESETS[name].encoder, **fields)
        return cls(config, cameras=cameras, state_dim=state_dim, in_keys=in_keys, out_keys=out_keys)

    def train(self, mode: bool = True) -> ObservationEncoder:
        """As ``nn.Module.train``, but frozen backbones stay in eval mode."""
        super().train(mode)
        for backbone, frozen in ((self.vision, self.vision_frozen), (self.text, self.text_frozen)):
            if frozen and backbone is not None:
                backbone.eval()
        return self

    def num_parameters(self) -> tuple[int, int]:
        """``(total, trainable)`` parameter counts."""
        params = list(self.parameters())
        return sum(p.numel() for p in params), sum(p.numel() for p in params if p.requires_grad)

    # -- input reading ------------------------------------------------------------------------
    def _images(self, td: TensorDictBase) -> torch.Tensor:
        """Every camera, as float in [0, 1]: ``[n * num_cameras, 3, H, W]``, frame-major."""
        dtype = self.text_type.dtype
        images = [
            camera_frames(td, key, self.image_size, dtype)
            for key in self.in_keys[: len(self.cameras)]
        ]
        return torch.stack(images, dim=1).flatten(0, 1)

    def _state(self, td: TensorDictBase) -> torch.Tensor:
        return proprio_frames(td, self.in_keys[-2], self.state_dim, self.text_type.dtype)

    def _instructions(self, td: TensorDictBase) -> list[str]:
        key, bs = self.in_keys[-1], tuple(td.batch_size)
        n = td.batch_size.numel()
        value = td.get(key, None)
        expected = f"one non-empty str per frame (NonTensorData / NonTensorStack, batch {list(bs)})"
        if value is None:
            raise ValueError(f"{key}: missing instruction; expected {expected}")
        if isinstance(value, (NonTensorData, NonTensorStack)):
            value = value.tolist()
        flat = [value] * n if isinstance(value, str) else _flatten(value, len(bs))
        if len(flat) != n:
            raise ValueError(f"{key}: expected {expected}, got {len(flat)} values for {n} frames")
        for s in flat:
            if not isinstance(s, str) or not s.strip():
                raise ValueError(f"{key}: expected {expected}, got {s!r}")
        return flat

    # -- text features ------------------------------------------------------------------------
    def _tokenize(self, texts: list[str]) -> list[list[int]]:
        key, limit = self.in_keys[-1], self.config.max_instruction_length
        ids = self.text.tokenize(texts)
        for i, (t, tok) in enumerate(zip(texts, ids, strict=True)):
            if len(tok) > limit:
                if not self.config.truncate_instruction:
                    raise ValueError(
                        f"{key}: instruction {t[:40]!r}... has {len(tok)} tokens; expected at "
                        f"most max_instruction_length={limit} (truncate_instruction=True keeps "
                        f"the first {limit})"
                    )
                ids[i] = tok[:limit]
        return ids

    def _cacheable(self) -> bool:
        if self.config.text_cache_size < 1:
            return False
        return not _trainable(self.text) or (not torch.is_grad_enabled() and not self.text.training)

    def _tag(self) -> tuple:
        """Storage and version of every text-backbone tensor: changes on any update or move."""
        tensors = [*self.text.parameters(), *self.text.buffers()]
        return tuple((t.data_ptr(), t._version) for t in tensors)

    def _backbone_text(self, texts: list[str]) -> list[torch.Tensor]:
        """Text-backbone tokens ``[len_i, C_t]`` of each distinct instruction (cached if allowed)."""
        cacheable = self._cacheable()
        if cacheable:
            tag = self._tag()
            if tag != self._cache_tag:
                self._cache.clear()
                self._cache_tag = tag
        inference = torch.is_inference_mode_enabled()
        found: dict[str, torch.Tensor] = {}
        if cacheable:
            for t in texts:
                hit = self._cache.get(t)
                if hit is not None and (inference or not hit.is_inference()):
                    self._cache.move_to_end(t)
                    found[t] = hit
        todo = [t for t in texts if t not in found]
        if todo:
            ids = self._tokenize(todo)
            device = self.text_type.device
            id_t = pad_sequence(
                [torch.tensor(i, dtype=torch.long) for i in ids],
                batch_first=True,
                padding_value=self.text.pad_id,
            ).to(device)
            lengths = torch.tensor([len(i) for i in ids], device=device)
            mask = torch.arange(id_t.shape[1], device=device) < lengths[:, None]
            grad = contextlib.nullcontext() if _trainable(self.text) else torch.no_grad()
            with grad:
                out = self.text(id_t, mask)
            for i, t in enumerate(todo):
                found[t] = out[i, : len(ids[i])]
                if cacheable:
                    self._cache[t] = found[t].clone()  # not a view that keeps the batch alive
            while len(self._cache) > self.config.text_cache_size:
                self._cache.popitem(last=False)
        return [found[t] for t in texts]

    def _instruction_tokens(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Projected tokens, left-padded ``[U, L, D]``, and padding ``[U, L]`` (``None``: none)."""
        stride = self.config.text_stride
        feats = [
            pool_tokens(f.to(self.text_type.dtype), stride) for f in self._backbone_text(texts)
        ]
        tokens = pad_sequence(feats, batch_first=True, padding_side="left")
        tokens = self.text_proj(tokens) + self.text_type
        lengths = [f.shape[0] for f in feats]
        if min(lengths) == max(lengths):
            return tokens, None
        L = tokens.shape[1]
        n_pad = torch.tensor([L - n for n in lengths], device=tokens.device)
        return tokens, torch.arange(L, device=tokens.device) < n_pad[:, None]

    # -- forward ------------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        bs = tuple(tensordict.batch_size)
        n, k = tensordict.batch_size.numel(), len(self.cameras)
        if n == 0:
            raise ValueError(f"tensordict: expected at least one frame, got batch_size {list(bs)}")
        state = self._state(tensordict)
        texts = self._instructions(tensordict)
        distinct = list(dict.fromkeys(texts))
        index = {t: i for i, t in enumerate(distinct)}
        tokens, pad = self._instruction_tokens(distinct)  # [U, L, D]
        inverse = torch.tensor([index[t] for t in texts], device=tokens.device)
        if pad is None:
            pooled = tokens.mean(dim=1)
        else:
            real = (~pad).unsqueeze(-1).to(tokens.dtype)
            pooled = (tokens * real).sum(dim=1) / real.sum(dim=1)

        cams = tokens.new_zeros(n, 0, 0, self.out_dim)
        if k:
            grad = contextlib.nullcontext() if _trainable(self.vision) else torch.no_grad()
            with grad:
                patches = self.vision(self._images(tensordict))
            cond = pooled[inverse].repeat_interleave(k, dim=0)
            cams = self.compressor(patches, cond).unflatten(0, (n, k)) + self.camera_embed
        own = torch.cat([cams.flatten(1, 2), self.proprio(state)[:, None]], dim=1)
        z = self.frame_encoder.encode_shared(tokens, own, inverse, pad)
        tensordict.set(self.out_keys[0], z.reshape(*bs, self.out_dim))
        return tensordict
