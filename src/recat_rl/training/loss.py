"""``ReCATLoss``: a chunked policy's imitation loss as a TorchRL ``LossModule``.

``ReCATLoss(policy)(batch)`` returns ``TensorDict({"loss_flow": L}, [])`` with ``L`` what
``policy.loss(batch)`` computes on a ``[B, T]`` batch of episodes: for ReCAT the flow-matching
loss ``mean || v_theta(x_tau, tau | z_t, m_t) - (a_chunk - eps) ||^2`` over the valid steps of
the sampled action chunks (:meth:`recat_rl.modules.policy.ReCATPolicy.loss`); for the Diffusion
Policy baseline its DDPM noise-prediction loss, named with ``term="diffusion"``. That is the
objective's only term (the losses have no auxiliary term), so the total ``sum of loss_* entries``
is ``L``. Like TorchRL's own imitation objectives (``BCLoss``, ``DiffusionBCLoss``, ``ACTLoss``) it
reads configurable keys (``set_keys(action=..., is_init=..., mask=...)``, listed in
``_AcceptedKeys``), declares ``in_keys`` / ``out_keys``, and is used like ``ClipPPOLoss``::

    td_out = loss(batch)
    total = sum(v for k, v in td_out.items() if k.startswith("loss_"))
    total.backward()

The policy is held as a plain submodule (``functional`` is False, as ``ClipPPOLoss(...,
functional=False)``): there is no target network, and ``loss.parameters()`` are the policy's.
The draws of the loss (chunk steps, noise, flow times) come from torch's global generator, as in
TorchRL's losses; the trainer seeds it and checkpoints its state.

Examples:
    >>> import torch
    >>> from recat_rl.modules.policy import ReCATPolicy
    >>> policy = ReCATPolicy.from_preset("tiny", action_dim=2, cameras=(), state_dim=3)
    >>> policy.set_normalization({"mean": torch.zeros(2), "std": torch.ones(2)})
    >>> loss = ReCATLoss(policy)
    >>> loss.out_keys, loss.in_keys[-3:]
    (['loss_flow'], ['is_init', 'action', ('collector', 'mask')])
    >>> from tensordict import TensorDict
    >>> batch = TensorDict({("observation", "state"): torch.randn(2, 5, 3),
    ...                     "action": torch.randn(2, 5, 2),
    ...                     "is_init": torch.zeros(2, 5, 1, dtype=torch.bool),
    ...                     "language_instruction": "count", }, [2, 5])
    >>> batch["is_init"][:, 0] = True
    >>> td_out = loss(batch)
    >>> td_out["loss_flow"].shape, td_out["loss_flow"].requires_grad
    (torch.Size([]), True)
"""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from recat_rl import keys
from recat_rl.modules.policy import ChunkedPolicy

MASK = ("collector", "mask")
_CANONICAL = {"action": keys.ACTION, "is_init": keys.IS_INIT, "mask": MASK}


class ReCATLoss(LossModule):
    """The imitation loss of ``policy`` (a :class:`~recat_rl.modules.policy.ChunkedPolicy`) as a
    TorchRL ``LossModule`` returning ``TensorDict({"loss_<term>": loss}, [])`` (module docstring).

    Args:
        policy: the policy whose ``loss(batch)`` is taken.
        term: the name of the objective in the output key ``"loss_<term>"``.
    """

    @dataclass
    class _AcceptedKeys:
        """The input keys the loss reads, settable with :meth:`set_keys`.

        Attributes:
            action: the demonstrated actions ``[B, T, d_a]``. Defaults to ``"action"``.
            is_init: the episode starts ``[B, T, 1]``. Defaults to ``"is_init"``.
            mask: the valid (not padded) steps ``[B, T]``; optional in the batch (every step is
                valid without it). Defaults to ``("collector", "mask")``, the mask of TorchRL's
                ``SliceSampler``.
        """

        action: NestedKey = keys.ACTION
        is_init: NestedKey = keys.IS_INIT
        mask: NestedKey = MASK

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: ChunkedPolicy

    def __init__(self, policy: ChunkedPolicy, *, term: str = "flow") -> None:
        if not isinstance(policy, ChunkedPolicy):
            raise ValueError(f"policy: expected a ChunkedPolicy, got {type(policy).__name__}")
        if not isinstance(term, str) or not term.isidentifier():
            raise ValueError(f"term: expected a name like 'flow', got {term!r}")
        super().__init__()
        self.actor_network = policy
        self.term = f"loss_{term}"

    @property
    def functional(self) -> bool:
        """False: the policy is a plain submodule (no functional parameter copy)."""
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    @property
    def in_keys(self) -> list[NestedKey]:
        """The policy's observation keys, then the ``is_init``, ``action`` and ``mask`` keys."""
        observed = [k for k in self.actor_network.in_keys if not _is_state(k)]
        accepted = [self.tensor_keys.is_init, self.tensor_keys.action, self.tensor_keys.mask]
        return [k for k in observed if k not in accepted] + accepted

    @property
    def out_keys(self) -> list[str]:
        return [self.term]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``TensorDict({"loss_<term>": policy.loss(batch)}, [])`` on a ``[B, T]`` batch."""
        batch = tensordict
        renamed = {
            canonical: getattr(self.tensor_keys, name)
            for name, canonical in _CANONICAL.items()
            if getattr(self.tensor_keys, name) != canonical
        }
        if renamed:
            batch = tensordict.copy()  # shallow: the caller's tensordict is left as it was
            for canonical, key in renamed.items():
                if key in tensordict.keys(True):
                    batch.set(canonical, tensordict.get(key))
                elif canonical != MASK:
                    raise KeyError(
                        f"{key!r}: not in the batch (set_keys names it as {canonical!r})"
                    )
        return TensorDict({self.term: self.actor_network.loss(batch)}, [])


def _is_state(key: NestedKey) -> bool:
    """Whether ``key`` is recurrent state under ReCAT's namespace (memory, history, queue)."""
    return isinstance(key, tuple) and key[0] == keys.Z[0]
