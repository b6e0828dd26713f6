"""``ChunkedActionQueue``: replan action chunks only for the rows whose queue is empty.

Per row and control step (docs/design.md, "Policy step semantics"):

* if the row's queue is empty (it starts an episode, or has executed ``k`` actions of its
  chunk), the decoder samples a new chunk ``A [K, d_a]`` from ``(z_t, m_t)`` (N Euler steps of
  the flow, noise from the policy's seedable generator), un-normalized with the dataset
  statistics;
* the row emits ``action = A[position]`` and advances ``position``.

State (per row, under ``("recat", "queue")``): ``"chunk" [K, d_a]`` the chunk being executed,
``"position" []`` the index of the next action to emit; ``0`` (the zero state every episode
starts from: the primer's, or the one :class:`~recat_rl.modules.recurrent.RecurrentModule`
sets at ``is_init``) and ``k`` mean "empty", since a row that replans emits ``A[0]`` and stores
``1``. The base owns the modes, ``is_init``, state reads and the write-back; in recurrent mode
the queue steps through time (the default ``sequence``). The module writes
``"action"``, ``("vla_action", "chunk")`` (the chunk being executed, for every row),
``("recat", "queue", "replanned")`` (bool: this row sampled a new chunk at this step) and the
updated state under ``"next"``. An optional ``("recat", "queue", "noise") [K, d_a]`` per row is
the noise a replanning row samples its chunk from instead of the generator (a server draws it
from each session's own generator, so that a row's actions do not depend on the other rows).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from recat_rl.nn.decoder.transformer import FlowMatchingDecoder
    >>> from recat_rl.nn.normalizer import ActionNormalizer
    >>> dec = FlowMatchingDecoder(2, d_model=128, cond_dim=16, num_heads=4)
    >>> norm = ActionNormalizer.from_stats({"mean": torch.zeros(2), "std": torch.ones(2)})
    >>> queue = ChunkedActionQueue(dec, norm, execute=4)
    >>> td = TensorDict({("recat", "z"): torch.randn(3, 16), ("recat", "m"): torch.randn(3, 16),
    ...                  "is_init": torch.ones(3, 1, dtype=torch.bool),
    ...                  ("recat", "queue", "chunk"): torch.zeros(3, 16, 2),
    ...                  ("recat", "queue", "position"): torch.zeros(3, dtype=torch.long)}, [3])
    >>> out = queue(td)
    >>> out["action"].shape, out["vla_action", "chunk"].shape, out["next", "recat", "queue", "position"]
    (torch.Size([3, 2]), torch.Size([3, 16, 2]), tensor([1, 1, 1]))
"""

from __future__ import annotations

import torch

from recat_rl import keys
from recat_rl.modules.recurrent import RecurrentModule, Tensors
from recat_rl.nn.decoder.transformer import FlowMatchingDecoder
from recat_rl.nn.normalizer import ActionNormalizer

QUEUE_CHUNK = (*keys.QUEUE, "chunk")
QUEUE_POSITION = (*keys.QUEUE, "position")
REPLANNED = (*keys.QUEUE, "replanned")
QUEUE_NOISE = (*keys.QUEUE, "noise")


class ChunkedActionQueue(RecurrentModule):
    """Per-row action queues over a :class:`FlowMatchingDecoder`; see the module docstring.

    Args:
        decoder: the flow-matching decoder (``horizon`` = K).
        normalizer: action statistics; actions leave un-normalized.
        execute: k, the number of actions of each chunk executed before replanning (k <= K).
        num_steps: N, Euler steps of the flow at sampling.
        z_key / m_key: the decoder's conditioning (``m_key=None`` for a memoryless policy).
        m_valid_key: where ``m`` is a token sequence with empty slots (the short-history
            window), its validity ``[*B, n_m]`` (True = a real token); the decoder masks the
            rest (``m_pad``). ``None``: every token of ``m`` is real.
    """

    def __init__(
        self,
        decoder: FlowMatchingDecoder,
        normalizer: ActionNormalizer,
        *,
        execute: int = 4,
        num_steps: int = 4,
        z_key=keys.Z,
        m_key=keys.M,
        m_valid_key=None,
    ) -> None:
        if not 1 <= execute <= decoder.horizon:
            raise ValueError(
                f"execute: expected 1 <= k <= K={decoder.horizon} (the chunk length), got {execute}"
            )
        if num_steps < 1:
            raise ValueError(f"num_steps: expected N >= 1 Euler steps, got {num_steps}")
        if normalizer.action_dim != decoder.action_dim:
            raise ValueError(
                f"normalizer: statistics of dimension {normalizer.action_dim} do not match the "
                f"decoder's action_dim={decoder.action_dim}"
            )
        conditioning = [k for k in (z_key, m_key, m_valid_key) if k is not None]
        K, d = decoder.horizon, decoder.action_dim
        super().__init__(
            dict.fromkeys(conditioning),  # shapes checked by the decoder
            [keys.ACTION, keys.ACTION_CHUNK, REPLANNED],
            {QUEUE_CHUNK: ((K, d), torch.float32), QUEUE_POSITION: ((), torch.long)},
            optional_inputs=[QUEUE_NOISE],
        )
        self.decoder, self.normalizer = decoder, normalizer
        self.execute, self.num_steps = execute, num_steps
        self.z_key, self.m_key, self.m_valid_key = z_key, m_key, m_valid_key
        self.generator = torch.Generator()
        self.decoder_calls = 0  # number of decoder.sample calls (each on the rows that replan)

    def seed(self, seed: int) -> None:
        """Seed the sampling noise: the same seed gives the same rollout."""
        self.generator.manual_seed(seed)

    @torch.no_grad()
    def step(self, inputs: Tensors, state: Tensors) -> tuple[Tensors, Tensors]:
        """Replan the rows whose queue is empty, then emit every row's next action."""
        if not self.normalizer.fitted:
            raise ValueError(
                "normalizer: action statistics missing at inference; fit the policy on a dataset "
                "or load a checkpoint that carries them"
            )
        chunk, position = state[QUEUE_CHUNK].clone(), state[QUEUE_POSITION].clone()
        n = position.shape[0]
        replan = (position == 0) | (position >= self.execute)
        rows = replan.nonzero().squeeze(-1)
        if rows.numel():
            z = inputs[self.z_key][rows]
            m = inputs[self.m_key][rows] if self.m_key is not None else None
            g = self.generator if z.device.type == "cpu" else None
            options = {}
            if self.m_valid_key is not None:
                options["m_pad"] = ~inputs[self.m_valid_key][rows]
            if QUEUE_NOISE in inputs:
                options["noise"] = inputs[QUEUE_NOISE][rows].to(device=z.device, dtype=z.dtype)
            sampled = self.decoder.sample(z, m, num_steps=self.num_steps, generator=g, **options)
            chunk[rows] = self.normalizer.unnormalize(sampled).to(chunk.dtype)
            position[rows] = 0
            self.decoder_calls += 1
        action = chunk[torch.arange(n), position]
        outputs = {keys.ACTION: action, keys.ACTION_CHUNK: chunk, REPLANNED: replan}
        return outputs, {QUEUE_CHUNK: chunk, QUEUE_POSITION: position + 1}
