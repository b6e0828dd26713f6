"""``ReCATPolicy``: observation encoder -> recurrent memory -> flow-matching decoder + action queue.

A :class:`~tensordict.nn.TensorDictSequential` of four TensorDict modules (docs/design.md, "Policy
step semantics"):

1. ``encoder`` (:class:`ObservationEncoder`): cameras, proprioception, instruction -> ``z_t``;
2. ``memory`` (:class:`RecurrentMemory`): ``z_t`` and its state -> ``m_t`` (advances every step,
   also while a chunk executes);
3. ``queue`` (:class:`ChunkedActionQueue`): for the rows whose queue is empty (or that start an
   episode) the ``decoder`` samples a K-step chunk with N Euler steps; every row emits one action.

``memory=None`` builds the memoryless baseline (the decoder sees only ``z``). The memory slot
takes any recurrent TensorDict module that reads ``z``, ``"is_init"`` and its state keys and has
``state_keys()`` and ``make_tensordict_primer()``; the decoder is conditioned on its first out
key: ``("recat", "m")`` of :class:`RecurrentMemory` or :class:`GatedRetrievalMemory` (one token),
or the ``[W, D]`` window ``("recat", "history", "features")`` of :class:`ShortHistory` (W
tokens; the slots before the episode start are zeros). :func:`recat_rl.modules.memory.build_memory`
names every baseline.

Training (:meth:`ReCATPolicy.loss`) takes ``[B, T]`` episode batches in TorchRL's recurrent
mode: the encoder runs in parallel over time, the memory as one causal scan (``is_init`` resets
inside rows), and the decoder's flow-matching loss is taken on the action chunks
``a_t .. a_{t+K-1}`` starting at ``decoder_steps`` random steps per row (all steps if ``None``),
with padding masks where a chunk runs past its episode's end (or past the row).

Examples:
    >>> import torch
    >>> policy = ReCATPolicy.from_preset("small", action_dim=8, cameras=("side",), state_dim=9)
    >>> policy.encoder is policy[0], policy.memory is policy[1], policy.decoder is policy[2].decoder
    (True, True, True)
    >>> total, trainable = policy.num_parameters()
    >>> total == trainable
    True
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TypeVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.envs import Compose
from torchrl.modules import set_recurrent_mode
from torchrl.modules.utils import get_primers_from_module

from recat_rl import keys
from recat_rl.modules.action_queue import ChunkedActionQueue
from recat_rl.modules.configuration import (
    DEFAULT_ACTION_DIM,
    DEFAULT_CAMERAS,
    DEFAULT_STATE_DIM,
    PolicyConfig,
    PolicyFamily,
    register_policy_family,
)
from recat_rl.modules.encoder import ObservationEncoder
from recat_rl.modules.memory import RecurrentMemory, build_memory
from recat_rl.modules.pretrained import load_pretrained, save_pretrained
from recat_rl.modules.recurrent import without_next_state
from recat_rl.nn import parameter_counts
from recat_rl.nn.decoder.transformer import FlowMatchingDecoder
from recat_rl.nn.normalizer import MODES, ActionNormalizer
from recat_rl.ops._checks import segment_ids


def episode_targets(
    batch: TensorDictBase, action_dim: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The checked loss inputs of a ``[B, T]`` batch of episodes: ``actions [B, T, action_dim]``,
    ``is_init [B, T]`` and the valid-step mask (``("collector", "mask")``, else ``"mask"``,
    else ``None``). Another batch shape or action width is a ``ValueError`` naming both.

    Examples:
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({"action": torch.zeros(2, 3, 4),
        ...                     "is_init": torch.zeros(2, 3, 1, dtype=torch.bool)}, [2, 3])
        >>> [None if t is None else tuple(t.shape) for t in episode_targets(batch, 4)]
        [(2, 3, 4), (2, 3), None]
        >>> episode_targets(batch, 8)
        Traceback (most recent call last):
        ...
        ValueError: 'action': expected shape [2, 3, 8], got [2, 3, 4]
    """
    if batch.ndim != 2:
        raise ValueError(
            f"batch: expected a [B, T] tensordict of episodes, got shape {list(batch.shape)}"
        )
    B, T = batch.shape
    actions = batch.get(keys.ACTION)
    if actions.shape != (B, T, action_dim):
        raise ValueError(
            f"{keys.ACTION!r}: expected shape {[B, T, action_dim]}, got {list(actions.shape)}"
        )
    is_init = batch.get(keys.IS_INIT).reshape(B, T)
    return actions, is_init, batch.get(("collector", "mask"), batch.get("mask", None))


def chunk_targets(
    actions: torch.Tensor, is_init: torch.Tensor, horizon: int, valid: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Action chunks ``A[b, t] = actions[b, t : t + K]`` and their padding masks.

    ``actions [B, T, d]``, ``is_init [B, T]``: step ``t + j`` pads chunk ``t`` when it lies past
    the row's end, in a later episode, or where ``valid`` is false.
    Returns ``chunks [B, T, K, d]`` (zeros where padded) and ``pad [B, T, K]`` (True = padded).

    Examples:
        >>> a = torch.arange(5.).view(1, 5, 1)
        >>> init = torch.tensor([[True, False, False, True, False]])
        >>> chunks, pad = chunk_targets(a, init, horizon=3)
        >>> chunks[0, 1, :, 0].tolist(), pad[0, 1].tolist()
        ([1.0, 2.0, 0.0], [False, False, True])
    """
    B, T = actions.shape[:2]
    seg = segment_ids(is_init, B, T, actions.device)
    idx = torch.arange(T, device=actions.device).view(T, 1) + torch.arange(
        horizon, device=actions.device
    )
    inside = idx < T  # [T, K]
    idx = idx.clamp(max=T - 1)
    same = seg[:, idx] == seg.unsqueeze(-1)  # [B, T, K]
    pad = ~(inside & same)
    if valid is not None:
        pad |= ~valid[:, idx]
    chunks = actions[:, idx].masked_fill(pad.unsqueeze(-1), 0.0)
    return chunks, pad


def loss_steps(
    B: int,
    T: int,
    decoder_steps: int | None,
    valid: torch.Tensor | None,
    generator: torch.Generator | None,
    device: torch.device,
) -> torch.Tensor:
    """The steps ``[B, n]`` whose chunks enter a loss: ``decoder_steps`` distinct random valid
    steps per row (drawn on the CPU from ``generator``), or every step (``None`` or >= T).

    Examples:
        >>> loss_steps(2, 5, None, None, None, torch.device("cpu")).tolist()[0]
        [0, 1, 2, 3, 4]
        >>> valid = torch.tensor([[True, True, False, False, False]])
        >>> sorted(loss_steps(1, 5, 2, valid, None, torch.device("cpu")).tolist()[0])
        [0, 1]
    """
    if decoder_steps is None or decoder_steps >= T:
        return torch.arange(T, device=device).expand(B, T)
    scores = torch.rand(B, T, generator=generator, device="cpu").to(device)
    if valid is not None:
        scores = scores.masked_fill(~valid.reshape(B, T), -1.0)
    return scores.topk(decoder_steps, dim=1).indices


P = TypeVar("P", bound="ChunkedPolicy")
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
"""``torch.compile`` modes :meth:`ChunkedPolicy.compile_step` accepts."""


class ChunkedPolicy(TensorDictSequential):
    """What every chunked imitation policy here shares (``ReCATPolicy``, ``DiffusionPolicy``):
    a sequence of TensorDict modules ending in a :class:`ChunkedActionQueue` (``self.queue``),
    with ``decoder`` / ``normalizer``, parameter counts, seeding and the primers of its stateful
    parts. Subclasses give ``loss(batch, generator)`` and ``summary()``.
    """

    queue: ChunkedActionQueue

    @property
    def decoder(self):
        """The queue's chunk sampler (``horizon``, ``action_dim``, ``sample``)."""
        return self.queue.decoder

    @property
    def normalizer(self) -> ActionNormalizer:
        return self.queue.normalizer

    def num_parameters(self) -> tuple[int, int]:
        """``(total, trainable)`` parameter counts."""
        return parameter_counts(self)

    def seed(self, seed: int) -> None:
        """Seed the sampling noise of the decoder: the same seed gives the same rollout."""
        self.queue.seed(seed)

    _owns_tensordict_primers = True  # get_primers_from_module(policy) asks only the method below

    def make_tensordict_primer(self) -> Compose:
        """Primers of every stateful part, in order (memory or history, then the queue), as
        :func:`torchrl.modules.utils.get_primers_from_module` collects them."""
        found = get_primers_from_module(self.module, warn=False)
        return found if isinstance(found, Compose) else Compose(*[] if found is None else [found])

    def compile_step(self, mode: str | None = None) -> torch.nn.Module:
        """This policy's forward wrapped in ``torch.compile(self, mode=mode)``, for the serving
        and evaluation step (a ``[1]`` tensordict in sequential mode, no autograd): the same
        modules and parameters, so it gives the eager step's actions up to float rounding.

        ``mode`` is one of :data:`COMPILE_MODES`; ``None`` picks ``"reduce-overhead"`` (CUDA
        graphs) when the parameters are on CUDA, torch's ``"default"`` elsewhere. The policy
        itself stays eager. The step has data-dependent branches (the finiteness checks of the
        inputs, which rows replan), at which dynamo breaks the graph: it compiles the pieces in
        between. Tested on CPU in ``"default"`` mode; the CUDA-graph path is not run (no GPU).
        Under CUDA graphs a call's outputs live in memory that the next call overwrites: copy
        what is kept across steps (``.clone()``, ``.cpu()``). Compiling is lazy: the first calls
        trace and compile (about a minute for the tiny preset on a loaded 2-core CPU).

        Examples:
            >>> policy = ReCATPolicy.from_preset("tiny", action_dim=2, cameras=(), state_dim=3)
            >>> type(policy.compile_step()).__name__
            'OptimizedModule'
            >>> policy.compile_step("fast")  # doctest: +ELLIPSIS
            Traceback (most recent call last):
            ...
            ValueError: mode: expected None or one of ('default', 'reduce-overhead', ...), got 'fast'
        """
        if mode is None:
            cuda = next(self.parameters()).device.type == "cuda"
            mode = "reduce-overhead" if cuda else "default"
        elif mode not in COMPILE_MODES:
            raise ValueError(f"mode: expected None or one of {COMPILE_MODES}, got {mode!r}")
        return torch.compile(self, mode=mode)

    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Write ``config.json`` (``self.config.to_dict()``) and ``model.safetensors`` to
        ``directory`` atomically (:func:`recat_rl.modules.pretrained.save_pretrained`); return it.
        """
        return save_pretrained(self, directory)

    @classmethod
    def from_pretrained(cls: type[P], path: str | os.PathLike, *, ema: bool = False) -> P:
        """The policy saved at ``path`` (a pretrained folder or a training run folder), rebuilt
        from its ``config.json`` and loaded with its weights (``ema``: the EMA weights when the
        folder has them), in eval mode; a folder of another family than ``cls`` is an error
        (:func:`recat_rl.modules.pretrained.load_pretrained`).

        Examples:
            >>> import tempfile
            >>> from recat_rl.modules.configuration import PolicyConfig
            >>> policy = PolicyConfig(preset="tiny").build()
            >>> folder = policy.save_pretrained(tempfile.mkdtemp() + "/policy")
            >>> type(ChunkedPolicy.from_pretrained(folder)).__name__
            'ReCATPolicy'
        """
        return load_pretrained(path, cls, ema=ema)


class ReCATPolicy(ChunkedPolicy):
    """Encoder, memory and chunked flow-matching decoder as one TorchRL policy."""

    def __init__(
        self,
        encoder: ObservationEncoder,
        memory: TensorDictModuleBase | None,
        decoder: FlowMatchingDecoder,
        normalizer: ActionNormalizer | None = None,
        *,
        execute: int = 4,
        num_steps: int = 4,
        decoder_steps: int | None = 16,
    ) -> None:
        normalizer = normalizer or ActionNormalizer(decoder.action_dim)
        queue = ChunkedActionQueue(
            decoder,
            normalizer,
            execute=execute,
            num_steps=num_steps,
            m_key=memory.out_keys[0] if memory is not None else None,
            m_valid_key=getattr(memory, "valid_key", None),
        )
        super().__init__(*[m for m in (encoder, memory, queue) if m is not None])
        self.encoder, self.memory, self.queue = encoder, memory, queue
        self.decoder_steps = decoder_steps

    @classmethod
    def from_config(cls, config: PolicyConfig) -> ReCATPolicy:
        """The policy of a (resolved) :class:`PolicyConfig`: its encoder at the model width
        ``config.encoder.width``, the memory of ``config.memory`` at that width, and a decoder
        whose keys and values (``z``, ``m``) have that width; ``memory.kind == "none"`` gives the
        memoryless baseline (decoder conditioning ``"none"``). The policy family ``recat``."""
        enc, dec = config.encoder, config.decoder
        width = enc.width
        encoder = ObservationEncoder(
            enc,
            cameras=DEFAULT_CAMERAS if config.cameras is None else config.cameras,
            state_dim=config.state_dim or DEFAULT_STATE_DIM,
        )
        memory = build_memory(config.memory, width)
        decoder = FlowMatchingDecoder(
            config.action_dim or DEFAULT_ACTION_DIM,
            horizon=dec.horizon,
            d_model=dec.width or width,
            cond_dim=width,
            num_blocks=dec.num_blocks,
            num_heads=dec.num_heads,
            conditioning="none" if memory is None else dec.conditioning,
            memory_dropout=0.0 if memory is None else dec.memory_dropout,
        )
        policy = cls(
            encoder,
            memory,
            decoder,
            execute=dec.execute,
            num_steps=dec.num_steps,
            decoder_steps=dec.decoder_steps,
        )
        policy.normalizer.mode = config.normalization
        return policy

    @classmethod
    def from_preset(cls, name: str = "small", **fields) -> ReCATPolicy:
        """``from_config(PolicyConfig(preset=name, **fields))``."""
        return cls.from_config(PolicyConfig(preset=name, **fields))

    def summary(self) -> str:
        """One line: parts, widths and parameter counts."""
        total, trainable = self.num_parameters()
        if isinstance(self.memory, RecurrentMemory):
            mem = "+".join(self.memory.mixer.layers)
        else:
            mem = "none" if self.memory is None else type(self.memory).__name__
        return (
            f"ReCATPolicy(z={self.encoder.config.width}, memory={mem}, "
            f"K={self.decoder.horizon}, k={self.queue.execute}, N={self.queue.num_steps}, "
            f"conditioning={self.decoder.conditioning}): {total / 1e6:.2f}M params, "
            f"{trainable / 1e6:.2f}M trainable"
        )

    def set_normalization(self, stats: Mapping[str, torch.Tensor], mode: str | None = None) -> None:
        """Load action statistics (``mean``/``std``, ``min``/``max`` or ``q01``/``q99``) into the
        model; a dimension other than the policy's ``action_dim`` is an error. A new ``mode``
        is recorded in ``policy.config`` too, so that :meth:`save_pretrained` saves it."""
        if mode is not None:
            if mode not in MODES:
                raise ValueError(f"mode: expected one of {list(MODES)}, got {mode!r}")
            self.normalizer.mode = mode
            config = getattr(self, "config", None)
            if config is not None and config.normalization != mode:
                self.config = dataclasses.replace(config, normalization=mode)
        self.normalizer.set_stats(dict(stats))

    # -- training ----------------------------------------------------------------------
    def loss(self, batch: TensorDictBase, generator: torch.Generator | None = None) -> torch.Tensor:
        """Flow-matching loss on a ``[B, T]`` batch of episodes (see the module docstring).

        Needs the observation keys, ``"action" [B, T, d_a]`` and ``"is_init"``; an optional
        ``("collector", "mask")`` / ``"mask"`` marks valid steps.
        """
        actions, is_init, valid = episode_targets(batch, self.decoder.action_dim)
        B, T = batch.shape
        td = batch.select(
            *self.encoder.in_keys,
            keys.IS_INIT,
            *(self.memory.state_keys() if self.memory else []),
            strict=False,
        )
        with set_recurrent_mode(True), without_next_state(self):  # the loss reads no next state
            self.encoder(td)
            if self.memory is not None:
                self.memory(td)
        chunks, pad = chunk_targets(actions, is_init, self.decoder.horizon, valid)
        steps = loss_steps(B, T, self.decoder_steps, valid, generator, actions.device)
        rows = torch.arange(B, device=actions.device).unsqueeze(-1)
        z = td.get(keys.Z)[rows, steps].flatten(0, 1)
        m_key, m_valid_key = self.queue.m_key, self.queue.m_valid_key
        m = td.get(m_key)[rows, steps].flatten(0, 1) if m_key is not None else None
        m_pad = None
        if m_valid_key is not None:
            m_pad = ~td.get(m_valid_key)[rows, steps].flatten(0, 1)
        target = self.normalizer.normalize(chunks[rows, steps].flatten(0, 1))
        return self.decoder.loss(
            target,
            z,
            m,
            pad_mask=pad[rows, steps].flatten(0, 1),
            generator=generator,
            **({"m_pad": m_pad} if m_pad is not None else {}),
        )


register_policy_family("recat", PolicyFamily(ReCATPolicy.from_config))
