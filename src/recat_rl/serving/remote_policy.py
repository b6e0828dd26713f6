"""``RemotePolicy``: a TorchRL policy whose steps run on a ``recat-rl serve`` server.

It drives one unbatched TorchRL env (one robot) through a :class:`PolicyClient`: at a step
with ``"is_init"`` (the env's :class:`~torchrl.envs.InitTracker`) it resets the session with the
tensordict's ``"language_instruction"`` and ``seed``; every step sends the cameras under
``("observation", "image")`` and ``("observation", "state")`` and writes the served
``"action"`` (and ``("vla_action", "chunk")``). The server keeps the memory, so the env needs no
primer. With the same checkpoint and seed, ``env.rollout(T, RemotePolicy(client, seed=s))``
gives the actions of the in-process policy after ``policy.seed(s)`` (tests/test_serving.py).

Examples:
    >>> RemotePolicy(PolicyClient("ws://127.0.0.1:8000"))  # not connected: no spec yet
    Traceback (most recent call last):
    ...
    ValueError: client: expected a connected PolicyClient (call connect() first)
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from recat_rl import keys
from recat_rl.serving.client import PolicyClient, observation_from_tensordict


class RemotePolicy(TensorDictModuleBase):
    """``client``'s session as a TorchRL policy of one unbatched env (module docstring)."""

    def __init__(self, client: PolicyClient, *, seed: int = 0) -> None:
        super().__init__()
        if not client.spec:
            raise ValueError("client: expected a connected PolicyClient (call connect() first)")
        self.client, self.seed = client, seed
        cameras = [keys.image(c) for c in client.spec["cameras"]]
        self.in_keys = [*cameras, keys.STATE, keys.INSTRUCTION, keys.IS_INIT]
        self.out_keys = [keys.ACTION, keys.ACTION_CHUNK]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_size != ():
            raise ValueError(
                f"tensordict: expected one unbatched env step (batch_size []), got "
                f"{list(tensordict.batch_size)}; use one client per robot"
            )
        if bool(tensordict.get(keys.IS_INIT).item()):
            self.client.reset(str(tensordict.get_non_tensor(keys.INSTRUCTION)), seed=self.seed)
        reply = self.client.step(observation_from_tensordict(tensordict), chunk=True)
        tensordict.set(keys.ACTION, torch.from_numpy(reply.action.copy()))
        tensordict.set(keys.ACTION_CHUNK, torch.from_numpy(reply.chunk.copy()))
        return tensordict
