"""Vision and text backbones of the observation encoder, behind one small protocol.

* vision: ``backbone(images [N, 3, H, W] float in [0, 1]) -> patch grid [N, grid * grid, out_dim]``
  (row-major patches), with attributes ``image_size``, ``grid``, ``out_dim``;
* text: ``backbone.tokenize(texts) -> list of token-id lists`` (no truncation, no padding),
  ``backbone(ids [N, L] long, mask [N, L] bool, True = real token) -> tokens [N, L, out_dim]``,
  with attributes ``out_dim`` and ``pad_id``; the output at a real position depends only on the
  real tokens of its row.

Both carry ``lora_targets``: the names of the submodules that LoRA adapts (:mod:`.lora`).

Built-in (no download, trainable by default): :class:`ConvPatchVision` and a byte-level
tokenizer with :class:`ByteTextEncoder`. Pretrained (weights on disk only, never downloaded):
:class:`PretrainedVision` (a CLIP or SigLIP vision transformer saved with ``transformers``) and
:class:`PretrainedText` (a T5 encoder and its tokenizer), both from a folder written by
``save_pretrained``. :func:`resolve_model_path` finds such a folder given a path or a name in the
package's cache (``$RECAT_RL_CACHE``, default ``~/.cache/recat_rl/models``).

Examples:
    >>> import torch
    >>> vision = ConvPatchVision(image_size=32, grid=4, width=16)
    >>> vision(torch.rand(2, 3, 32, 32)).shape
    torch.Size([2, 16, 16])
    >>> text = ByteTextEncoder(width=16, num_layers=1, num_heads=2, max_length=8)
    >>> text.tokenize(["hi"])
    [[105, 106]]
    >>> ids, mask = torch.tensor([[105, 106, 0]]), torch.tensor([[True, True, False]])
    >>> text(ids, mask).shape
    torch.Size([1, 3, 16])
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
from torch import nn

from recat_rl.nn.mixers.attention import BidirectionalAttention
from recat_rl.ops._checks import check_shape


@runtime_checkable
class VisionBackbone(Protocol):
    """``images [N, 3, image_size, image_size] in [0, 1] -> [N, grid * grid, out_dim]``."""

    image_size: int
    grid: int
    out_dim: int
    lora_targets: tuple[str, ...]

    def __call__(self, images: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class TextBackbone(Protocol):
    """``tokenize(texts) -> ids``; ``(ids [N, L], mask [N, L]) -> [N, L, out_dim]``."""

    out_dim: int
    pad_id: int
    lora_targets: tuple[str, ...]

    def tokenize(self, texts: Sequence[str]) -> list[list[int]]: ...

    def __call__(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor: ...


# -- built-in ------------------------------------------------------------------------------------
class ConvPatchVision(nn.Module):
    """Small trainable convolutional patch encoder.

    ``x = 2 * image - 1``; two 3x3 convs (the first with stride 2, GELU after each) to
    ``stem_width`` channels; a patch conv with kernel = stride = ``image_size / (2 * grid)`` to
    ``width``; plus a learned position embedding per patch; LayerNorm. The convolutions run
    channels-last (the output is the same up to rounding).
    """

    lora_targets = ("stem.0", "stem.2", "patch")

    def __init__(
        self, image_size: int = 224, grid: int = 16, width: int = 768, stem_width: int | None = None
    ) -> None:
        super().__init__()
        if grid < 1 or image_size % (2 * grid):
            raise ValueError(
                f"image_size: expected a multiple of 2 * grid = {2 * grid}, got {image_size}"
            )
        self.image_size, self.grid, self.out_dim = image_size, grid, width
        s = stem_width or max(width // 4, 16)
        p = image_size // (2 * grid)
        self.stem = nn.Sequential(
            nn.Conv2d(3, s, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(s, s, 3, padding=1),
            nn.GELU(),
        )
        self.patch = nn.Conv2d(s, width, p, stride=p)
        self.pos = nn.Parameter(torch.randn(grid * grid, width) * 0.02)
        self.norm = nn.LayerNorm(width)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        size = self.image_size
        check_shape("images", images, (None, 3, size, size), ("N", "C", "H", "W"))
        # channels-last convolutions: 1.4x faster forward + backward on CPU (oneDNN)
        x = (2 * images - 1).contiguous(memory_format=torch.channels_last)
        x = self.patch(self.stem(x)).flatten(2).transpose(1, 2)
        return self.norm(x + self.pos)


class _TextBlock(nn.Module):
    """Pre-norm Transformer block: ``h + Attn(norm(h))``, ``h + MLP(norm(h))``."""

    def __init__(self, width: int, num_heads: int, mlp_ratio: int) -> None:
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.attn = BidirectionalAttention(width, num_heads=num_heads)
        self.fc1, self.fc2 = (
            nn.Linear(width, mlp_ratio * width),
            nn.Linear(mlp_ratio * width, width),
        )

    def forward(self, h: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        h = h + self.attn(self.norm1(h), key_padding_mask=pad)
        return h + self.fc2(nn.functional.gelu(self.fc1(self.norm2(h))))


class ByteTextEncoder(nn.Module):
    """Byte-level tokenizer + small Transformer encoder.

    Tokens are the UTF-8 bytes shifted by one (``id = byte + 1``; ``0`` is padding), so any text
    is representable and nothing needs a vocabulary file. ``tokens = LayerNorm(Blocks(E[ids] +
    pos))`` with a learned position embedding of ``max_length`` positions and padded keys masked.
    """

    lora_targets = ("qkv", "out_proj", "fc1", "fc2")
    pad_id = 0
    vocab_size = 257

    def __init__(
        self,
        width: int = 256,
        num_layers: int = 2,
        num_heads: int = 4,
        max_length: int = 128,
        mlp_ratio: int = 4,
    ) -> None:
        super().__init__()
        self.out_dim, self.max_length = width, max_length
        self.embed = nn.Embedding(self.vocab_size, width, padding_idx=self.pad_id)
        self.pos = nn.Parameter(torch.randn(max_length, width) * 0.02)
        self.blocks = nn.ModuleList(
            _TextBlock(width, num_heads, mlp_ratio) for _ in range(num_layers)
        )
        self.norm = nn.LayerNorm(width)

    def tokenize(self, texts: Sequence[str]) -> list[list[int]]:
        return [[b + 1 for b in t.encode("utf-8")] for t in texts]

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        check_shape("ids", ids, (None, None), ("N", "L"))
        check_shape("mask", mask, ids.shape, ("N", "L"))
        L = ids.shape[1]
        if self.max_length < L:
            raise ValueError(f"ids: expected at most max_length={self.max_length} tokens, got {L}")
        h = self.embed(ids) + self.pos[:L]
        for block in self.blocks:
            h = block(h, ~mask)
        return self.norm(h)


# -- pretrained ----------------------------------------------------------------------------------
def cache_dir() -> Path:
    """The package's model cache: ``$RECAT_RL_CACHE`` or ``~/.cache/recat_rl/models``."""
    return Path(os.environ.get("RECAT_RL_CACHE", "~/.cache/recat_rl/models")).expanduser()


def resolve_model_path(name_or_path: str | os.PathLike) -> Path:
    """A folder holding a ``save_pretrained`` model (``config.json``): the path itself, or
    ``cache_dir() / name``. Raises ``FileNotFoundError`` naming every place looked at.

    Examples:
        >>> resolve_model_path("/no/such/model")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        FileNotFoundError: pretrained model '/no/such/model': no config.json in /no/such/model ...
    """
    raw = Path(name_or_path).expanduser()
    candidates = [raw] if raw.is_absolute() else [raw, cache_dir() / raw]
    for c in candidates:
        if (c / "config.json").is_file():
            return c
    looked = " or ".join(str(c) for c in candidates)
    raise FileNotFoundError(
        f"pretrained model {str(name_or_path)!r}: no config.json in {looked} (expected a folder "
        "written by save_pretrained; nothing is downloaded)"
    )


def _image_stats(path: Path, model_type: str) -> tuple[list[float], list[float]]:
    """``image_mean`` / ``image_std`` from ``preprocessor_config.json``, else the family's."""
    pre = path / "preprocessor_config.json"
    if pre.is_file():
        cfg = json.loads(pre.read_text())
        if "image_mean" in cfg and "image_std" in cfg:
            return cfg["image_mean"], cfg["image_std"]
    if model_type.startswith("clip"):
        return [0.48145466, 0.4578275, 0.40821073], [0.26862954, 0.26130258, 0.27577711]
    return [0.5, 0.5, 0.5], [0.5, 0.5, 0.5]


class PretrainedVision(nn.Module):
    """A CLIP or SigLIP vision transformer from a local ``save_pretrained`` folder.

    ``images in [0, 1] -> (images - mean) / std -> last hidden state`` without the CLS token
    (CLIP), i.e. ``[N, grid * grid, hidden_size]`` with ``grid = image_size / patch_size``.
    """

    lora_targets = ("q_proj", "k_proj", "v_proj", "out_proj")

    def __init__(self, name_or_path: str | os.PathLike) -> None:
        super().__init__()
        from transformers import AutoConfig, CLIPVisionModel, SiglipVisionModel

        path = resolve_model_path(name_or_path)
        model_type = AutoConfig.from_pretrained(path, local_files_only=True).model_type
        classes = {
            "clip": CLIPVisionModel,
            "clip_vision_model": CLIPVisionModel,
            "siglip": SiglipVisionModel,
            "siglip_vision_model": SiglipVisionModel,
        }
        if model_type not in classes:
            raise ValueError(
                f"{path}: expected a CLIP or SigLIP model ({sorted(classes)}), got {model_type!r}"
            )
        try:
            self.model = classes[model_type].from_pretrained(path, local_files_only=True)
        except OSError as e:
            raise FileNotFoundError(f"pretrained vision model at {path}: {e}") from e
        cfg = self.model.config
        self.image_size, self.out_dim = cfg.image_size, cfg.hidden_size
        self.grid = cfg.image_size // cfg.patch_size
        self.skip = 1 if model_type.startswith("clip") else 0  # CLIP prepends a CLS token
        mean, std = _image_stats(path, model_type)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        size = self.image_size
        check_shape("images", images, (None, 3, size, size), ("N", "C", "H", "W"))
        x = ((images - self.mean) / self.std).to(self.model.dtype)
        return self.model(pixel_values=x).last_hidden_state[:, self.skip :].to(images.dtype)


class PretrainedText(nn.Module):
    """A T5 encoder and its tokenizer from a local ``save_pretrained`` folder.

    ``tokenize`` uses the folder's tokenizer with its special tokens (T5 appends ``</s>``);
    ``forward`` returns the encoder's last hidden state ``[N, L, d_model]``.
    """

    lora_targets = ("q", "k", "v", "o")

    def __init__(self, name_or_path: str | os.PathLike) -> None:
        super().__init__()
        from transformers import AutoConfig, AutoTokenizer, T5EncoderModel

        path = resolve_model_path(name_or_path)
        model_type = AutoConfig.from_pretrained(path, local_files_only=True).model_type
        if model_type != "t5":
            raise ValueError(f"{path}: expected a T5 model, got {model_type!r}")
        try:
            self.tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
            self.model = T5EncoderModel.from_pretrained(path, local_files_only=True)
        except OSError as e:
            raise FileNotFoundError(f"pretrained text model at {path}: {e}") from e
        if self.tokenizer.pad_token_id is None:
            raise ValueError(f"{path}: the tokenizer defines no pad token")
        self.pad_id, self.out_dim = self.tokenizer.pad_token_id, self.model.config.d_model

    def tokenize(self, texts: Sequence[str]) -> list[list[int]]:
        return self.tokenizer(list(texts), add_special_tokens=True)["input_ids"]

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        check_shape("ids", ids, (None, None), ("N", "L"))
        check_shape("mask", mask, ids.shape, ("N", "L"))
        return self.model(input_ids=ids, attention_mask=mask.long()).last_hidden_state
