"""``PolicyClient``: a robot's side of ``recat-rl serve`` (blocking, one memory session).

::

    with PolicyClient("ws://gpu-box:8000", token="...") as client:
        client.reset("transfer two scoops of beans into the bowl", seed=0)
        while running:
            action = client.act({"image": {"side": side, "wrist": wrist}, "state": q})

The connection is the session: the server keeps this robot's memory, action queue and step
counter for as long as it is open. If it is lost (network, server restart, idle expiry), the
memory of the episode is gone, so every later :meth:`~PolicyClient.act` raises
:class:`SessionLostError` naming the cause; nothing restarts the memory silently in the middle of an
episode. :meth:`~PolicyClient.reset` (a new episode) reconnects. A reply that does not come
within ``timeout_s`` closes the session too (a late reply could no longer be matched to its
request) and raises :class:`ServingTimeoutError`.

A request the server refuses (a malformed observation, a step before reset) raises
:class:`ServerError` with the server's code and message; the session is unchanged and goes on.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> td = TensorDict({("observation", "image", "side"): torch.zeros(3, 8, 8, dtype=torch.uint8),
    ...                  ("observation", "state"): torch.zeros(8)}, [])
    >>> obs = observation_from_tensordict(td)
    >>> sorted(obs["image"]), obs["state"].dtype
    (['side'], dtype('float32'))
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from recat_rl import keys
from recat_rl.serving import protocol

if TYPE_CHECKING:  # the client itself needs no torch
    from tensordict import TensorDictBase


class ServingError(RuntimeError):
    """The server refused a request (``code``: its machine-readable reason)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code


class SessionLostError(ConnectionError):
    """The connection, and with it the episode's memory, is gone; ``reset()`` starts anew."""


class ServingTimeoutError(SessionLostError, TimeoutError):
    """No reply within the client's timeout; the session was closed."""


class ServerRefusedError(ConnectionError):
    """The server refused the connection (``status``: 401 wrong token, 503 server full)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(f"HTTP {status}: {message}")
        self.status = status


@dataclass
class StepReply:
    """One step's answer: the action ``[d_a]``, the session's step count after it, whether a
    chunk was sampled at this step, the size of the batch it ran in and that forward's wall time
    on the server (ms), and the chunk being executed ``[K, d_a]`` (only when asked for)."""

    action: np.ndarray
    step: int
    replanned: bool
    batch: int
    forward_ms: float
    chunk: np.ndarray | None = None


def observation_from_tensordict(td: TensorDictBase) -> dict:
    """The wire observation of one unbatched TorchRL env tensordict: every camera under
    ``("observation", "image")`` and ``("observation", "state")`` as numpy arrays."""
    images = td.get(keys.IMAGE)
    return {
        "image": {name: images.get(name).numpy() for name in images.keys()},
        "state": td.get(keys.STATE).numpy(),
    }


class PolicyClient:
    """One robot's memory session on a ``recat-rl serve`` server (see the module docstring).

    ``token``: sent as ``Authorization: Bearer <token>`` (default: ``$RECAT_RL_SERVE_TOKEN``);
    ``timeout_s``: for connecting and for each reply.
    """

    def __init__(self, url: str, *, token: str | None = None, timeout_s: float = 10.0) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s: expected a positive number, got {timeout_s}")
        self.url, self.timeout_s = url, timeout_s
        self.token = token if token is not None else os.environ.get(protocol.TOKEN_ENV)
        self._ws: ClientConnection | None = None
        self._lost: str | None = None
        self.session: str | None = None
        self.spec: dict = {}

    # -- connection ----------------------------------------------------------------------------
    def connect(self) -> PolicyClient:
        """Open a new session (closing the current one)."""
        self.close()
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        try:
            self._ws = connect(
                self.url,
                additional_headers=headers,
                open_timeout=self.timeout_s,
                max_size=protocol.MAX_MESSAGE_BYTES,
                compression=protocol.COMPRESSION,
                legacy=True,  # a connection held across calls, closed by close()
            )
        except InvalidStatus as err:
            body = err.response.body.decode(errors="replace").strip()
            raise ServerRefusedError(err.response.status_code, body) from None
        except TimeoutError:
            raise ServingTimeoutError(
                f"{self.url}: no handshake within {self.timeout_s} s"
            ) from None
        self._lost = None
        hello = self._receive()
        self.session, self.spec = hello["session"], hello["spec"]
        return self

    def close(self) -> None:
        """End the session (the server frees it)."""
        if self._ws is not None:
            try:
                self._ws.send(protocol.encode({"type": "close"}))
                self._ws.close()
            except ConnectionClosed:
                pass
            self._ws = None
        self._lost = "closed by the client"

    def __enter__(self) -> PolicyClient:
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    def _lose(self, cause: str) -> SessionLostError:
        self._lost = cause
        if self._ws is not None:
            self._ws.close()
            self._ws = None
        return SessionLostError(
            f"session {self.session} lost ({cause}); its memory is gone: call "
            "reset() to start a new episode"
        )

    def _receive(self) -> dict:
        try:
            data = self._ws.recv(timeout=self.timeout_s)
        except TimeoutError:
            self._lose(f"no reply within {self.timeout_s} s")
            raise ServingTimeoutError(
                f"{self.url}: no reply within {self.timeout_s} s; the session was closed"
            ) from None
        except ConnectionClosed as err:
            reason = err.rcvd.reason if err.rcvd is not None else "no close frame"
            code = err.rcvd.code if err.rcvd is not None else None
            raise self._lose(f"connection closed, code {code}: {reason}") from None
        message = protocol.decode(data)
        if message["type"] == "error":
            raise ServingError(message["code"], message["message"])
        return message

    def _request(self, message: dict) -> dict:
        if self._ws is None:
            raise SessionLostError(
                f"session {self.session} lost ({self._lost}); call reset() to start a new episode"
            )
        try:
            self._ws.send(protocol.encode(message))
        except ConnectionClosed as err:
            raise self._lose(f"connection closed: {err}") from None
        return self._receive()

    # -- episodes --------------------------------------------------------------------------------
    def reset(self, instruction: str | None = None, *, seed: int = 0) -> int:
        """Start a new episode (zero memory, empty queue; noise seeded with ``seed``),
        reconnecting first if the session was lost. Returns the episode number."""
        if self._ws is None:
            self.connect()
        return self._request({"type": "reset", "instruction": instruction, "seed": seed})["episode"]

    def step(
        self, observation: dict, *, instruction: str | None = None, chunk: bool = False
    ) -> StepReply:
        """One control step: ``observation = {"image": {camera: uint8 [3, H, W]}, "state":
        float32 [d_p]}`` (see ``self.spec``); ``instruction`` replaces the episode's."""
        message = {"type": "step", "observation": observation, "chunk": chunk}
        if instruction is not None:
            message["instruction"] = instruction
        reply = self._request(message)
        fields = ("action", "step", "replanned", "batch", "forward_ms")
        return StepReply(*(reply[f] for f in fields), chunk=reply.get("chunk"))

    def act(self, observation: dict) -> np.ndarray:
        """The action ``[d_a]`` for one observation (see :meth:`step`)."""
        return self.step(observation).action
