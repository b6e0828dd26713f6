"""``GatedRetrievalMemory``: a FIFO store of past features, read by gated cross-attention.

The gated retrieval baseline (Gated Memory Policy, Gao et al. 2026), as a TorchRL recurrent
module that drops into :class:`~recat_rl.modules.policy.ReCATPolicy` in place of the memory:
it reads ``("recat", "z")`` and writes ``("recat", "m") = g_t * retrieve(z_t, store_t)`` (the
equations are in :mod:`recat_rl.baselines.retrieval.attention`) and the gate ``("recat", "retrieval", "gate")``.

The store: every ``write_every``-th step of an episode (episode steps 0, w, 2w, ...) ``z`` is
written after the read, into a FIFO of ``capacity`` slots (the oldest entry is overwritten), so
step ``t`` reads the last ``capacity`` written features of steps ``< t`` of its own episode
(none at ``t = 0``: ``m_0 = 0``). State (TorchRL style): ``("recat", "retrieval", "store")
[*B, C, D]`` (write number ``n`` lives in slot ``n mod C``) and the episode step
``("recat", "retrieval", "count") [*B]``; written to ``("next", key)``, zeroed at
``"is_init"``.

Its ``sequence`` (recurrent mode, :func:`~torchrl.modules.set_recurrent_mode`) projects keys and
values once over ``[stored store (C), z_0 .. z_{T-1}]`` and gathers, for every step, the ``C``
entries its store holds: no loop over time. Modes, ``is_init``, state reads and the
``("next", key)`` write-back are :class:`~recat_rl.modules.recurrent.RecurrentModule`'s. In eval
mode (hard gate) recurrent and step-by-step outputs agree to float tolerance.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> mem = GatedRetrievalMemory(16, capacity=4, write_every=2, num_heads=2).eval()
    >>> td = TensorDict({("recat", "z"): torch.randn(3, 16),
    ...                  "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3])
    >>> out = mem(td)
    >>> out["recat", "m"].abs().sum().item()  # the first step has an empty store
    0.0
    >>> out["next", "recat", "retrieval", "store"].shape, out["next", "recat", "retrieval", "count"]
    (torch.Size([3, 4, 16]), tensor([1, 1, 1]))
"""

from __future__ import annotations

import torch
from tensordict.utils import NestedKey

from recat_rl import keys
from recat_rl.baselines.history import episode_steps, gather_steps
from recat_rl.baselines.retrieval.attention import GatedRetrieval
from recat_rl.modules.recurrent import RecurrentModule, Tensors


class GatedRetrievalMemory(RecurrentModule):
    """Store of past features + :class:`~recat_rl.baselines.retrieval.attention.GatedRetrieval` (module
    docstring).

    Args:
        width: ``D``.
        capacity: ``C``, slots of the FIFO store.
        write_every: ``w``, write ``z`` at episode steps ``0, w, 2w, ...``.
        num_heads / temperature: of the retrieval attention and its gate.
        in_key / out_key / gate_key / store_key / count_key / is_init_key: the keys.
    """

    def __init__(
        self,
        width: int,
        capacity: int = 32,
        write_every: int = 10,
        *,
        num_heads: int = 4,
        temperature: float = 1.0,
        in_key: NestedKey = keys.Z,
        out_key: NestedKey = keys.M,
        gate_key: NestedKey = keys.RETRIEVAL_GATE,
        store_key: tuple[str, ...] = keys.RETRIEVAL_STORE,
        count_key: tuple[str, ...] = keys.RETRIEVAL_COUNT,
        is_init_key: NestedKey = keys.IS_INIT,
    ) -> None:
        for name, value in (("capacity", capacity), ("write_every", write_every)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
        super().__init__(
            {in_key: (width,)},
            [out_key, gate_key],
            {store_key: ((capacity, width), torch.float32), count_key: ((), torch.long)},
            is_init_key=is_init_key,
        )
        self.retrieval = GatedRetrieval(width, num_heads=num_heads, temperature=temperature)
        self.width, self.capacity, self.write_every = width, capacity, write_every
        self.in_key, self.out_key, self.gate_key = in_key, out_key, gate_key
        self.store_key, self.count_key = store_key, count_key

    @property
    def d_model(self) -> int:
        return self.width

    def _slots(self, writes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Write number held by each of the ``C`` slots after ``writes [...]`` writes, and
        whether it exists: slot ``r`` holds the latest ``n < writes`` with ``n = r mod C``."""
        r = torch.arange(self.capacity, device=writes.device)
        n = writes.unsqueeze(-1) - 1 - (writes.unsqueeze(-1) - 1 - r) % self.capacity
        return n, n >= 0

    def step(self, inputs: Tensors, state: Tensors) -> tuple[Tensors, Tensors]:
        """Read the store by gated cross-attention, then write ``z_t`` on a write step."""
        z, store, count = inputs[self.in_key], state[self.store_key], state[self.count_key]
        w = self.write_every
        writes = (count + w - 1) // w  # writes at steps 0, w, ... < count
        _, valid = self._slots(writes)
        m, g = self.retrieval(z, self.retrieval.keys_values(store.to(z.dtype)), valid)
        rows = torch.nonzero(count % w == 0).squeeze(-1)
        new = store.clone()
        new[rows, writes[rows] % self.capacity] = z[rows].to(new.dtype)
        return {self.out_key: m, self.gate_key: g}, {self.store_key: new, self.count_key: count + 1}

    def sequence(
        self, inputs: Tensors, state0: Tensors, reset: torch.Tensor | None
    ) -> tuple[Tensors, Tensors]:
        """Every step's read by one projection of the stored store and ``z_0 .. z_{T-1}``."""
        z, store0, count0 = inputs[self.in_key], state0[self.store_key], state0[self.count_key]
        N, T, _ = z.shape
        C, w = self.capacity, self.write_every
        dev = z.device
        # ext[:, k] for k < C: the stored entry of write number n0 - C + k; then z_0 .. z_T-1
        n0 = ((count0 + w - 1) // w).view(N, 1)
        past = gather_steps(store0, (n0 - C + torch.arange(C, device=dev)) % C)
        kv = self.retrieval.keys_values(torch.cat([past.to(z.dtype), z], dim=1))
        tau = episode_steps(reset, count0, T)
        pos = torch.arange(T, device=dev).expand(N, T)

        def index(writes, t, tau):  # ext index and validity of every slot's entry
            n, valid = self._slots(writes)
            p = t.unsqueeze(-1) - tau.unsqueeze(-1) + n * w  # row step of write n
            n0_ = n0.view(N, *[1] * (n.dim() - 1))
            i = torch.where(p >= 0, C + p, C - (n0_ - n))
            return i.clamp(min=0), valid

        i, valid = index((tau + w - 1) // w, pos, tau)  # [N, T, C]
        m, g = self.retrieval(z, gather_steps(kv, i), valid)
        ext = torch.cat([past.to(z.dtype), z], dim=1)
        end = tau[:, -1]
        i_end, valid_end = index(end // w + 1, pos[:, -1], end)  # after the last step's write
        last = gather_steps(ext, i_end).masked_fill(~valid_end.unsqueeze(-1), 0.0)
        final = {self.store_key: last.to(store0.dtype), self.count_key: end + 1}
        return {self.out_key: m, self.gate_key: g}, final

    def extra_repr(self) -> str:
        return f"width={self.width}, capacity={self.capacity}, write_every={self.write_every}"
