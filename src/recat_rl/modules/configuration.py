"""What builds a policy: :class:`PolicyConfig` (nested frozen dataclasses, saved with every
checkpoint as ``config.json``), the one table of sizes :data:`PRESETS`, and the registry of policy
families that build it (:data:`POLICY_FAMILIES`).

The tree::

    PolicyConfig(policy, preset, encoder, memory, decoder, action_dim, state_dim, cameras,
                 normalization)
      encoder: EncoderConfig   frame encoder, backbones (built-in or pretrained + LoRA)
      memory:  MemoryConfig    kind, rule, depth, state width, attention context, baselines' sizes
      decoder: DecoderConfig   conditioning, depth, heads, K, k, N, chunks per loss

Presets: a field whose default is ``None`` and that :data:`PRESETS` sets (every width, depth and
head count) takes the value of ``PRESETS[preset]`` when it is left ``None``; a field that is set
wins. So ``PolicyConfig(preset="paper")`` is the paper's model and ``PolicyConfig(preset="paper",
memory=MemoryConfig(max_context=8192))`` the same with a longer attention context. The model
width is written once, ``encoder.width``: it is the width of ``z``, of the memory and of the
decoder's keys and values (and the decoder's own width unless ``decoder.width`` is set).

The core registers the ``recat`` family (:meth:`ReCATPolicy.from_config
<recat_rl.modules.policy.ReCATPolicy.from_config>`); the baselines (:mod:`recat_rl.baselines`)
register ``diffusion``.

Examples:
    >>> cfg = PolicyConfig(preset="tiny", memory=MemoryConfig(kind="none"))
    >>> cfg.encoder.width, cfg.memory.d_state, cfg.decoder.num_blocks
    (64, 16, 2)
    >>> cfg.build().memory is None
    True
    >>> PolicyConfig.from_dict(cfg.to_dict()) == cfg
    True
    >>> PolicyConfig.from_dict({"preset": "tiny", "memory": False}).memory.kind  # an old run's
    'none'
    >>> PolicyConfig(memory=MemoryConfig(d_state=0))
    Traceback (most recent call last):
    ...
    ValueError: memory.d_state: expected a positive int, got 0
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from recat_rl.nn.decoder.transformer import CONDITIONINGS
from recat_rl.nn.normalizer import MODES

if TYPE_CHECKING:
    from recat_rl.modules.policy import ChunkedPolicy

# without a dataset to read them from: the PyBullet Panda tasks' (joint targets + gripper width)
DEFAULT_ACTION_DIM, DEFAULT_STATE_DIM, DEFAULT_CAMERAS = 8, 8, ("side", "wrist")


@dataclass(frozen=True)
class EncoderConfig:
    """The observation encoder (:class:`~recat_rl.modules.encoder.ObservationEncoder`).

    ``None`` in a field marked *preset* means the preset's value. ``vision_backbone`` /
    ``text_backbone``: a folder (or a name in the package cache) of a pretrained CLIP/SigLIP
    vision model / T5 encoder; ``None`` builds the built-in backbone (trainable). ``freeze_*``:
    ``None`` freezes pretrained backbones and trains built-in ones; a frozen backbone gets LoRA
    of rank ``*_lora_rank`` (``0``: frozen without LoRA).
    """

    width: int | None = None
    """preset: the model width, of z, of the memory and of the decoder's keys and values"""
    image_size: int | None = None
    """preset: camera resolution of the built-in vision backbone (a pretrained one has its own)"""
    grid: int | None = None
    """preset: patch grid side of the built-in vision backbone"""
    num_global: int | None = None
    """preset: global query tokens per camera of the token compressor"""
    window: int | None = None
    """preset: side of the compressor's local windows (one token per window)"""
    pattern: str | tuple[str, ...] = "hybrid"
    """frame-encoder mixer pattern: hybrid, transformer, ssm, or one mixer name per layer"""
    frame_layers: int | None = None
    """preset: depth of a named frame-encoder pattern"""
    num_heads: int | None = None
    """preset: attention heads of the compressor and the frame encoder"""
    mixer_options: dict[str, dict[str, int]] | None = None
    """preset: per-mixer options of the frame encoder, e.g. {mamba2: {d_state: 16}}"""
    vision_backbone: str | None = None
    """folder of a pretrained CLIP/SigLIP vision model (None: the built-in one)"""
    text_backbone: str | None = None
    """folder of a pretrained T5 encoder and its tokenizer (None: the built-in byte-level one)"""
    vision_width: int | None = None
    """width of the built-in vision backbone (None: the model width)"""
    text_width: int | None = None
    """width of the built-in text backbone (None: the model width)"""
    text_layers: int | None = None
    """preset: layers of the built-in text backbone"""
    text_heads: int | None = None
    """preset: heads of the built-in text backbone"""
    max_instruction_length: int | None = None
    """preset: most tokens of an instruction"""
    text_stride: int | None = None
    """preset: instruction features averaged into one frame-encoder token"""
    truncate_instruction: bool = False
    """keep the first max_instruction_length tokens of a longer instruction (else refuse it)"""
    freeze_vision: bool | None = None
    """freeze the vision backbone (None: frozen when pretrained)"""
    freeze_text: bool | None = None
    """freeze the text backbone (None: frozen when pretrained)"""
    vision_lora_rank: int = 16
    """LoRA rank of a frozen vision backbone (0: none)"""
    text_lora_rank: int = 8
    """LoRA rank of a frozen text backbone (0: none)"""
    text_cache_size: int = 1024
    """instructions whose text features are cached (LRU)"""

    def __post_init__(self) -> None:
        check_fields("encoder", self)


@dataclass(frozen=True)
class MemoryConfig:
    """The memory (:func:`~recat_rl.modules.memory.build_memory`): its kind and their options.

    ``None`` in a field marked *preset* means the preset's value. The memory's width is the
    model width (``EncoderConfig.width``).
    """

    kind: str = "recat"
    """recat, none, recurrent_only, attention_only, and the baselines' lstm, gru, short_history,
    gated_retrieval"""
    rule: str = "mamba2"
    """update rule of the recurrent blocks (recat, recurrent_only; parameters matched to
    Mamba-2): mamba2, mamba3, gated_deltanet, gated_deltanet2"""
    num_blocks: int = 6
    """memory depth (the paper's sweep: 2 vs 6); the attention block is block num_blocks // 2"""
    d_state: int | None = None
    """preset: Mamba-2 state width (the paper's sweep: 32, 64, 128, 256)"""
    head_dim: int | None = None
    """preset: Mamba-2 head width"""
    num_heads: int | None = None
    """preset: heads of the attention block (and of gated retrieval's read)"""
    max_context: int | None = None
    """preset: KV-cache length of the attention block (steps it attends over)"""
    history_window: int = 8
    """short_history: frames in the window (the current one included)"""
    history_stride: int = 10
    """short_history: control steps between two frames of the window"""
    retrieval_capacity: int = 32
    """gated_retrieval: slots of the FIFO store of past features"""
    retrieval_every: int = 10
    """gated_retrieval: write z to the store every this many steps"""

    def __post_init__(self) -> None:
        check_fields("memory", self)


@dataclass(frozen=True)
class DecoderConfig:
    """The flow-matching decoder and the action queue around it.

    ``None`` in a field marked *preset* means the preset's value.
    """

    conditioning: str = "cross_attention"
    """how m enters the decoder: cross_attention, late_fusion, adaln, scale, gate"""
    memory_dropout: float = 0.0
    """probability of zeroing m per training sample (the paper's memory-dropout variant)"""
    width: int | None = None
    """width of the action tokens (None: the model width)"""
    num_blocks: int | None = None
    """preset: Transformer blocks"""
    num_heads: int | None = None
    """preset: attention heads"""
    horizon: int = 16
    """K: actions per sampled chunk"""
    execute: int = 4
    """k: actions executed per chunk"""
    num_steps: int = 4
    """N: Euler steps of the flow"""
    decoder_steps: int | None = 32
    """chunks per episode in each loss (None: every step)"""

    def __post_init__(self) -> None:
        check_fields("decoder", self)


@dataclass(frozen=True)
class Preset:
    """The sizes of one preset: the fields of each part that it sets."""

    encoder: EncoderConfig
    memory: MemoryConfig
    decoder: DecoderConfig


# -- validation: every rule of every part, in one place -------------------------------------------
_POSITIVE = {  # fields that must be positive ints (None allowed where the default is None)
    "encoder": (
        "width", "image_size", "grid", "num_global", "window", "frame_layers", "num_heads",
        "vision_width", "text_width", "text_layers", "text_heads", "max_instruction_length",
        "text_stride",
    ),
    "memory": (
        "num_blocks", "d_state", "head_dim", "num_heads", "max_context", "history_window",
        "history_stride", "retrieval_capacity", "retrieval_every",
    ),
    "decoder": ("width", "num_blocks", "num_heads", "horizon", "execute", "num_steps",
                "decoder_steps"),
}  # fmt: skip
_NON_NEGATIVE = {"encoder": ("vision_lora_rank", "text_lora_rank", "text_cache_size")}


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def check_fields(part: str, config) -> None:
    """Refuse a degenerate field value of one part (``ValueError`` naming ``part.field``):
    counts and sizes positive ints (or ``None`` where that is the default), ranks and cache
    sizes ints >= 0, ``memory_dropout`` in ``[0, 1)``, ``conditioning`` a known variant.

    Examples:
        >>> DecoderConfig(execute=-1)
        Traceback (most recent call last):
        ...
        ValueError: decoder.execute: expected a positive int, got -1
    """
    nullable = {f.name for f in dataclasses.fields(config) if "None" in str(f.type)}
    for name in _POSITIVE.get(part, ()):
        value = getattr(config, name)
        if value is None and name in nullable:
            continue
        if not _is_int(value) or value < 1:
            hint = " or None" if name in nullable and name not in _preset_names(part) else ""
            raise ValueError(f"{part}.{name}: expected a positive int{hint}, got {value!r}")
    for name in _NON_NEGATIVE.get(part, ()):
        value = getattr(config, name)
        if not _is_int(value) or value < 0:
            raise ValueError(f"{part}.{name}: expected an int >= 0, got {value!r}")
    if part == "decoder":
        dropout = config.memory_dropout
        if (
            isinstance(dropout, bool)
            or not isinstance(dropout, (int, float))
            or not 0 <= dropout < 1
        ):
            raise ValueError(f"decoder.memory_dropout: expected a float in [0, 1), got {dropout!r}")
        variants = [c for c in CONDITIONINGS if c != "none"]  # memory.kind none sets "none"
        if config.conditioning not in variants:
            raise ValueError(
                f"decoder.conditioning: unknown {config.conditioning!r}; expected one of {variants}"
            )
    if part == "encoder" and isinstance(config.pattern, str) and not config.pattern:
        raise ValueError("encoder.pattern: expected a pattern name or mixer names, got ''")


def _preset_names(part: str) -> tuple[str, ...]:
    return preset_fields({"encoder": EncoderConfig, "memory": MemoryConfig,
                          "decoder": DecoderConfig}[part])  # fmt: skip


PRESETS: dict[str, Preset] = {
    # the paper: 2 x 224^2 cameras, 16x16 grid, 64 global + 16 local = 80 tokens per camera; a
    # 6-layer hybrid frame encoder; 6 memory blocks (Mamba-2 d_state 128, attention over 4096
    # steps); a 4-block decoder; width 768 throughout
    "paper": Preset(
        EncoderConfig(
            width=768, image_size=224, grid=16, num_global=64, window=4, frame_layers=6,
            num_heads=12, mixer_options={}, text_layers=2, text_heads=12,
            max_instruction_length=128, text_stride=1,
        ),
        MemoryConfig(d_state=128, head_dim=64, num_heads=12, max_context=4096),
        DecoderConfig(num_blocks=4, num_heads=12),
    ),
    # the same structure, CPU-sized: 64^2 images, 8x8 grid, 12 + 4 = 16 tokens per camera; SSD
    # chunks of 16 (within-frame sequences are short: half the CPU time of chunks of 64); byte
    # text pooled 4 to 1 (bytes give ~4x more tokens than subwords)
    "small": Preset(
        EncoderConfig(
            width=128, image_size=64, grid=8, num_global=12, window=4, frame_layers=6,
            num_heads=4, mixer_options={"mamba2": {"d_state": 16, "head_dim": 32, "chunk_size": 16}},
            text_layers=2, text_heads=4, max_instruction_length=96, text_stride=4,
        ),
        MemoryConfig(d_state=32, head_dim=32, num_heads=4, max_context=1024),
        DecoderConfig(num_blocks=4, num_heads=4),
    ),
    # tests and the CPU demo: 32^2 images, 4x4 grid, 4 + 4 = 8 tokens per camera, a 2-layer
    # hybrid frame encoder (2.5x faster to train than 6 layers), a 2-block decoder
    "tiny": Preset(
        EncoderConfig(
            width=64, image_size=32, grid=4, num_global=4, window=2, frame_layers=2,
            num_heads=2, mixer_options={"mamba2": {"d_state": 16, "head_dim": 16, "chunk_size": 64}},
            text_layers=1, text_heads=2, max_instruction_length=96, text_stride=4,
        ),
        MemoryConfig(d_state=16, head_dim=16, num_heads=2, max_context=1024),
        DecoderConfig(num_blocks=2, num_heads=2),
    ),
}  # fmt: skip
"""Every preset by name; ``PolicyConfig(preset=name)`` fills its unset sizes from here."""


def preset_fields(part: type) -> tuple[str, ...]:
    """The fields of a part (``EncoderConfig``, ...) that a preset sets: those whose default is
    ``None`` and that every preset gives a value.

    Examples:
        >>> preset_fields(DecoderConfig)
        ('num_blocks', 'num_heads')
    """
    name = {EncoderConfig: "encoder", MemoryConfig: "memory", DecoderConfig: "decoder"}[part]
    return tuple(
        f.name
        for f in dataclasses.fields(part)
        if f.default is None
        and all(getattr(getattr(p, name), f.name) is not None for p in PRESETS.values())
    )


def fill(part, base):
    """``part`` with each of its :func:`preset_fields` left ``None`` taken from ``base``.

    Examples:
        >>> fill(MemoryConfig(d_state=64), PRESETS["tiny"].memory).d_state
        64
        >>> fill(MemoryConfig(), PRESETS["tiny"].memory).max_context
        1024
    """
    given = {n: getattr(base, n) for n in preset_fields(type(part)) if getattr(part, n) is None}
    return dataclasses.replace(part, **given)


def _check_policy(config: PolicyConfig) -> None:
    """The checks across fields of a resolved :class:`PolicyConfig` (``ValueError`` naming the
    fields): families, kinds and their options, and the widths that must divide."""
    from recat_rl.modules.memory import MEMORY_KINDS, SWEPT_OPTIONS  # memory imports this module

    enc, mem, dec = config.encoder, config.memory, config.decoder
    for part, values in (("encoder", enc), ("memory", mem), ("decoder", dec)):
        for name in _preset_names(part):
            if getattr(values, name) is None:
                raise ValueError(
                    f"{part}.{name}: unset, and preset=None gives no value; expected an int"
                )
    if config.policy not in POLICY_FAMILIES:
        raise ValueError(
            f"policy: unknown family {config.policy!r}; expected one of {list(POLICY_FAMILIES)} "
            "(import recat_rl.baselines for the baselines')"
        )
    if mem.kind not in MEMORY_KINDS:
        raise ValueError(
            f"memory.kind: unknown {mem.kind!r}; expected one of {list(MEMORY_KINDS)} "
            "(import recat_rl.baselines for the baselines')"
        )
    family = POLICY_FAMILIES[config.policy]
    if family.memory_kinds is not None and mem.kind not in family.memory_kinds:
        raise ValueError(
            f"memory.kind: policy={config.policy!r} takes one of {list(family.memory_kinds)}, "
            f"got {mem.kind!r}"
        )
    base = PRESETS[config.preset].memory if config.preset is not None else MemoryConfig()
    uses = MEMORY_KINDS[mem.kind].uses
    for name in SWEPT_OPTIONS:
        reference = getattr(base, name)
        if name not in uses and reference is not None and getattr(mem, name) != reference:
            raise ValueError(
                f"memory.{name}: {getattr(mem, name)!r} has no effect on memory.kind="
                f"{mem.kind!r}; expected the preset's {reference!r}"
            )
    if mem.kind == "none" and (dec.conditioning != "cross_attention" or dec.memory_dropout):
        raise ValueError(
            "decoder.conditioning / decoder.memory_dropout: memory.kind='none' has no memory "
            f"path; expected the defaults, got conditioning={dec.conditioning!r}, "
            f"memory_dropout={dec.memory_dropout}"
        )
    width = enc.width
    for name, heads, of in (
        ("encoder.num_heads", enc.num_heads, width),
        ("memory.num_heads", mem.num_heads, width),
        ("memory.head_dim", mem.head_dim, 2 * width),  # Mamba-2's inner width: expand 2
        ("decoder.num_heads", dec.num_heads, dec.width or width),
    ):
        if of % heads:
            raise ValueError(f"{name}: expected a divisor of {of} (from the widths), got {heads}")
    if dec.execute > dec.horizon:
        raise ValueError(
            f"decoder.execute: expected at most decoder.horizon={dec.horizon}, got {dec.execute}"
        )
    if enc.vision_backbone is None and enc.image_size % (2 * enc.grid):
        raise ValueError(
            f"encoder.image_size: expected a multiple of 2 * encoder.grid = {2 * enc.grid}, got "
            f"{enc.image_size}"
        )
    if config.normalization not in MODES:
        raise ValueError(
            f"normalization: expected one of {list(MODES)}, got {config.normalization!r}"
        )
    for name in ("action_dim", "state_dim"):
        value = getattr(config, name)
        if value is not None and (not _is_int(value) or value < 1):
            raise ValueError(f"{name}: expected a positive int or None, got {value!r}")
    cameras = config.cameras
    if isinstance(cameras, str):
        raise ValueError(
            f"cameras: expected a tuple of camera names, got the string {cameras!r} "
            f"(write ({cameras!r},))"
        )
    if cameras is not None and (
        not all(isinstance(c, str) and c for c in cameras) or len(set(cameras)) != len(cameras)
    ):
        raise ValueError(f"cameras: expected distinct non-empty names, got {cameras!r}")


class DatasetShapes(Protocol):
    """What :meth:`PolicyConfig.for_data` reads of a dataset."""

    action_dim: int
    state_dim: int
    cameras: tuple[str, ...]


@dataclass(frozen=True)
class PolicyConfig:
    """What builds a policy (saved with every checkpoint as ``config.json``): see the module
    docstring for the tree and how a preset fills it.

    Every baseline and sweep of the paper's comparisons is a few nested fields away (named sets
    of overrides: :data:`recat_rl.training.methods.METHODS`). A resolved configuration keeps
    its values: ``dataclasses.replace(cfg, preset="paper")`` changes only the name, while
    ``PolicyConfig(preset="paper", ...)`` (or ``--policy.preset paper``) takes the paper's sizes.
    """

    policy: str = "recat"
    """the policy family: recat (encoder, memory, flow-matching decoder) or diffusion (Chi et al.'s
    Diffusion Policy; memory.kind none = DP, short_history = DP-H; it has its own sizes per
    preset, k = 8, 10 DDIM steps and min_max normalization, and reads encoder.image_size and
    decoder.decoder_steps of this configuration)"""
    preset: str | None = "small"
    """the sizes of the fields left unset: tiny (tests, CPU demo), small (CPU-sized) or paper
    (None: every size given)"""
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    action_dim: int | None = None
    """action dimension (default: the dataset's in training, else 8, the PyBullet Panda's)"""
    state_dim: int | None = None
    """proprioception dimension (default: the dataset's, else 8)"""
    cameras: tuple[str, ...] | None = None
    """camera names (default: the dataset's, else side and wrist)"""
    normalization: str = "mean_std"
    """action normalization: mean_std, min_max or quantile"""

    def __post_init__(self) -> None:
        for name, part in (
            ("encoder", EncoderConfig),
            ("memory", MemoryConfig),
            ("decoder", DecoderConfig),
        ):
            if not isinstance(getattr(self, name), part):
                raise ValueError(
                    f"{name}: expected a {part.__name__}, got {type(getattr(self, name)).__name__}"
                )
        if self.preset is not None:
            if self.preset not in PRESETS:
                raise ValueError(
                    f"preset: unknown {self.preset!r}; expected one of {list(PRESETS)} or None"
                )
            p = PRESETS[self.preset]
            for name in ("encoder", "memory", "decoder"):
                object.__setattr__(self, name, fill(getattr(self, name), getattr(p, name)))
        _check_policy(self)

    @classmethod
    def from_preset(cls, name: str, overrides: Mapping | None = None, **fields) -> PolicyConfig:
        """``PolicyConfig(preset=name, **fields)`` with ``overrides`` applied by
        :meth:`override` (dotted keys or nested dicts).

        Examples:
            >>> PolicyConfig.from_preset("tiny", {"memory.rule": "mamba3"}).memory.rule
            'mamba3'
        """
        return cls(preset=name, **fields).override(overrides or {})

    def override(self, changes: Mapping) -> PolicyConfig:
        """A copy with ``changes`` applied: top-level fields, ``"part.field"`` keys or nested
        dicts (``{"memory": {"kind": "none"}}``); an unknown field is a ``ValueError`` naming it
        and the closest known one.

        Examples:
            >>> cfg = PolicyConfig(preset="tiny").override({"memory.kind": "gru", "execute": 2})
            Traceback (most recent call last):
            ...
            ValueError: execute: not a PolicyConfig field (did you mean 'decoder.execute'?)
        """
        nested: dict[str, dict] = {}
        top: dict = {}
        for key, value in _dotted(changes).items():
            part, _, name = key.partition(".")
            if name:
                nested.setdefault(part, {})[name] = value
            else:
                top[key] = value
        known = _field_paths(type(self))
        for key in [*top, *(f"{p}.{n}" for p, names in nested.items() for n in names)]:
            if key not in known:
                close = difflib.get_close_matches(key, known, n=1, cutoff=0.4)
                close = close or [k for k in known if k.endswith("." + key)][:1]
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise ValueError(f"{key}: not a PolicyConfig field{hint}")
        parts = {p: dataclasses.replace(getattr(self, p), **v) for p, v in nested.items()}
        return dataclasses.replace(self, **top, **parts)

    def build(self) -> ChunkedPolicy:
        """The policy this configuration describes (untrained), built by its family; the
        policy keeps the configuration as ``policy.config``."""
        policy = POLICY_FAMILIES[self.policy].build(self)
        policy.config = self
        return policy

    def for_data(self, data: DatasetShapes) -> PolicyConfig:
        """This configuration with the dimensions and cameras a dataset has filled in where
        they are unset; a set one that the dataset contradicts is a ``ValueError``."""
        found = {"action_dim": data.action_dim, "state_dim": data.state_dim}
        for name, value in found.items():
            given = getattr(self, name)
            if given is not None and given != value:
                raise ValueError(
                    f"data: the dataset's {name.split('_')[0]}s have dimension {value}, the "
                    f"policy expects {name}={given}"
                )
        missing = sorted(set(self.cameras or ()) - set(data.cameras))
        if missing:
            raise ValueError(
                f"cameras: {missing} are not in the dataset; it has cameras {list(data.cameras)}"
            )
        cameras = data.cameras if self.cameras is None else self.cameras
        return dataclasses.replace(self, **found, cameras=cameras)

    def to_dict(self) -> dict:
        """JSON-ready nested dict (tuples as lists), as saved in ``config.json``."""
        return _jsonable(dataclasses.asdict(self))

    def flat_dict(self) -> dict:
        """``to_dict()`` with the parts' fields as ``"part.field"`` keys (for diffs).

        Examples:
            >>> PolicyConfig(preset="tiny").flat_dict()["memory.num_blocks"]
            6
        """
        return _dotted(self.to_dict())

    @classmethod
    def from_dict(cls, data: Mapping) -> PolicyConfig:
        """The configuration of a ``to_dict()`` dict, or of the flat dict of a run folder
        written before the nested configuration (:data:`FLAT_FIELDS` maps its fields). An
        unknown field is a ``ValueError`` naming it."""
        data = dict(data)
        if is_flat(data):
            data = nest_flat(data)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"policy config: unknown fields {unknown}; expected {sorted(known)}")
        parts = {"encoder": EncoderConfig, "memory": MemoryConfig, "decoder": DecoderConfig}
        for name, part in parts.items():
            given = dict(data.get(name) or {})
            names = {f.name for f in dataclasses.fields(part)}
            extra = sorted(set(given) - names)
            if extra:
                raise ValueError(
                    f"policy config: unknown fields {[f'{name}.{e}' for e in extra]}; expected "
                    f"some of {sorted(names)}"
                )
            if isinstance(given.get("pattern"), list):
                given["pattern"] = tuple(given["pattern"])
            data[name] = part(**given)
        if data.get("cameras") is not None:
            data["cameras"] = tuple(data["cameras"])
        return cls(**data)


FLAT_FIELDS: dict[str, str] = {
    "memory_rule": "memory.rule",
    "memory_blocks": "memory.num_blocks",
    "d_state": "memory.d_state",
    "history_window": "memory.history_window",
    "history_stride": "memory.history_stride",
    "retrieval_capacity": "memory.retrieval_capacity",
    "retrieval_every": "memory.retrieval_every",
    "conditioning": "decoder.conditioning",
    "memory_dropout": "decoder.memory_dropout",
    "execute": "decoder.execute",
    "num_steps": "decoder.num_steps",
    "decoder_steps": "decoder.decoder_steps",
    "frame_encoder": "encoder.pattern",
    "image_size": "encoder.image_size",
}
"""The fields of the flat ``config.json`` of older runs and where they live now (``memory``,
a kind name or a bool, becomes ``memory.kind``; ``policy``, ``preset``, ``action_dim``,
``state_dim``, ``cameras`` and ``normalization`` keep their names)."""


def is_flat(data: Mapping) -> bool:
    """Whether ``data`` is an older run's flat configuration (``memory`` not a dict)."""
    return not isinstance(data.get("memory", {}), Mapping) or any(k in FLAT_FIELDS for k in data)


def nest_flat(data: Mapping) -> dict:
    """An older run's flat configuration as a :meth:`PolicyConfig.from_dict` dict; ``None`` in
    a flat field meant the preset's value and stays unset.

    Examples:
        >>> nest_flat({"preset": "tiny", "memory": "gru", "memory_blocks": 2, "d_state": None})
        {'preset': 'tiny', 'memory': {'kind': 'gru', 'num_blocks': 2}}
    """
    out: dict = {}
    for key, value in data.items():
        if key == "memory":
            kind = ("recat" if value else "none") if isinstance(value, bool) else value
            out.setdefault("memory", {})["kind"] = kind
        elif key in FLAT_FIELDS:
            if value is None and key != "decoder_steps":
                continue
            part, name = FLAT_FIELDS[key].split(".")
            out.setdefault(part, {})[name] = value
        else:
            out[key] = value
    return out


def _field_paths(cls: type) -> list[str]:
    paths = []
    for f in dataclasses.fields(cls):
        part = {"encoder": EncoderConfig, "memory": MemoryConfig, "decoder": DecoderConfig}.get(
            f.name
        )
        if part is None:
            paths.append(f.name)
        else:
            paths += [f"{f.name}.{g.name}" for g in dataclasses.fields(part)]
    return paths


def _dotted(changes: Mapping) -> dict:
    """``{"memory": {"kind": "none"}, "decoder.execute": 2}`` -> dotted keys, one level."""
    out = {}
    for key, value in changes.items():
        if key in ("encoder", "memory", "decoder") and isinstance(value, Mapping):
            out.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            out[key] = value
    return out


def _jsonable(value):
    if isinstance(value, Mapping):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


@dataclass(frozen=True)
class PolicyFamily:
    """A way to build a policy from a :class:`PolicyConfig`: ``build(config)``; ``memory_kinds``
    are the memory kinds it takes (``None``: every registered kind)."""

    build: Callable[[PolicyConfig], ChunkedPolicy]
    memory_kinds: tuple[str, ...] | None = None


POLICY_FAMILIES: dict[str, PolicyFamily] = {}
"""Every policy family by name: ``recat`` (:mod:`recat_rl.modules.policy`) and the baselines'
(:func:`register_policy_family`)."""


def register_policy_family(name: str, family: PolicyFamily) -> None:
    """Make ``PolicyConfig(policy=name)`` build with ``family``. A taken name with another family
    is a ``ValueError``; the same pair again is a no-op.

    Examples:
        >>> register_policy_family("recat", POLICY_FAMILIES["recat"])  # already there
        >>> register_policy_family("recat", PolicyFamily(POLICY_FAMILIES["recat"].build))
        Traceback (most recent call last):
        ...
        ValueError: name: policy family 'recat' is taken; pick another name
    """
    if POLICY_FAMILIES.get(name, family) is not family:
        raise ValueError(f"name: policy family {name!r} is taken; pick another name")
    POLICY_FAMILIES[name] = family
