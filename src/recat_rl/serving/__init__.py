"""Serving a memory policy to robots: ``recat-rl serve`` and its client.

- :class:`PolicyClient` (:mod:`~recat_rl.serving.client`): a robot's blocking session;
- :mod:`~recat_rl.serving.protocol`: msgpack messages, numpy arrays as binary;
- :class:`~recat_rl.serving.server.PolicyServer`: one memory session per client
  (:mod:`~recat_rl.serving.session`), concurrent steps batched
  (:mod:`~recat_rl.serving.batcher`, :mod:`~recat_rl.serving.stepper`);
- :class:`~recat_rl.serving.remote_policy.RemotePolicy`: a served policy as a TorchRL policy.

This package imports only the client (numpy, msgpack, websockets); the server side imports
torch and the policy.

Examples:
    >>> from recat_rl.serving import PolicyClient
    >>> PolicyClient("ws://127.0.0.1:8000").session is None
    True
"""

from recat_rl.serving.client import (
    PolicyClient,
    ServerRefusedError,
    ServingError,
    ServingTimeoutError,
    SessionLostError,
    StepReply,
    observation_from_tensordict,
)

__all__ = [
    "PolicyClient",
    "ServerRefusedError",
    "ServingError",
    "ServingTimeoutError",
    "SessionLostError",
    "StepReply",
    "observation_from_tensordict",
]
