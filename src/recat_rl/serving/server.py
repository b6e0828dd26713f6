"""``PolicyServer``: a chunked memory policy behind a websocket, one memory session per client.

Per connection (protocol: :mod:`recat_rl.serving.protocol`):

* admission, at the HTTP handshake: with a ``token`` the request must carry
  ``Authorization: Bearer <token>`` (else ``401``); when every session slot is taken the answer
  is ``503`` (server full) and nothing is opened;
* the connection gets its own :class:`~recat_rl.serving.session.Session` (recurrent state,
  action queue, step counter, noise generator) and a ``hello`` reply with the policy's spec;
* ``reset`` starts an episode, ``step`` runs one control step through the :class:`Batcher`
  (concurrent steps of different sessions become one batched forward; see
  :class:`~recat_rl.serving.stepper.SessionStepper`), ``close`` ends the session;
* a message that cannot be decoded or checked gets an ``error`` reply and changes nothing; the
  session and every other session go on. A batched forward that fails is rerun row by row, so
  only the failing session gets the error;
* the session is freed when the client disconnects, and closed by the server (close code
  :data:`EXPIRED`) when it sends nothing for ``idle_timeout_s``.

A server bound to anything but a loopback address needs a token (``ValueError`` otherwise).

Examples:
    >>> is_loopback("127.0.0.1"), is_loopback("localhost"), is_loopback("0.0.0.0")
    (True, True, False)
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import logging
import signal
from collections.abc import Callable
from http import HTTPStatus

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from recat_rl.modules.policy import ChunkedPolicy
from recat_rl.serving import protocol
from recat_rl.serving.batcher import Batcher
from recat_rl.serving.session import ServerFullError, Session, SessionStore
from recat_rl.serving.stepper import SessionStepper, StepResult

log = logging.getLogger(__name__)

EXPIRED = 4000
"""websocket close code of a session expired for idleness"""
TRY_AGAIN_LATER = 1013
"""websocket close code of a connection refused because the server is full"""


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine only (``localhost`` or a loopback address)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class PolicyServer:
    """Serves ``policy`` to websocket clients (see the module docstring)."""

    def __init__(
        self,
        policy: ChunkedPolicy,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        token: str | None = None,
        max_sessions: int = 16,
        idle_timeout_s: float = 60.0,
        max_batch: int = 16,
        max_wait_s: float = 0.005,
    ) -> None:
        if not is_loopback(host) and not token:
            raise ValueError(
                f"host: binding to {host!r} (beyond localhost) requires a token (--token or "
                "RECAT_RL_SERVE_TOKEN), so that no one else can drive the policy"
            )
        self.stepper = SessionStepper(policy)
        self.store = SessionStore(max_sessions, idle_timeout_s)
        self.batcher = Batcher(
            self._run, max_batch=max_batch, max_wait_s=max_wait_s, expected=self.store.in_episode
        )
        self.host, self.port, self.token = host, port, token
        self._connections: dict[str, ServerConnection] = {}

    # -- admission -----------------------------------------------------------------------------
    def _admit(self, connection: ServerConnection, request):
        if self.token is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Bearer {self.token}".encode()):
                log.warning("refused %s: missing or wrong token", connection.remote_address)
                return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong token\n")
        if self.store.full:
            message = f"server full: {self.store.max_sessions} sessions in use; try again later\n"
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, message)
        return None

    # -- one connection ------------------------------------------------------------------------
    async def _handle(self, ws: ServerConnection) -> None:
        try:
            session = self.store.open(self.stepper.initial_state(), self.stepper.noise_shape)
        except ServerFullError as err:  # two handshakes raced for the last slot
            await ws.send(protocol.encode(protocol.error("server_full", str(err))))
            await ws.close(TRY_AGAIN_LATER, "server full")
            return
        self._connections[session.id] = ws
        log.info("session %s opened for %s", session.id, ws.remote_address)
        try:
            hello = {"type": "hello", "session": session.id, "spec": self.stepper.spec()}
            await ws.send(protocol.encode(hello))
            async for data in ws:
                session.touch()
                reply = await self._reply(session, data)
                if reply is None:
                    await ws.close(1000, "closed by the client")
                    break
                await ws.send(protocol.encode(reply))
                session.touch()
        except ConnectionClosed:
            pass
        finally:
            self.store.close(session)
            self._connections.pop(session.id, None)
            log.info("session %s closed", session.id)

    async def _reply(self, session: Session, data) -> dict | None:
        try:
            message = protocol.decode(data)
        except protocol.ProtocolError as err:
            return protocol.error("bad_message", str(err))
        kind = message["type"]
        if kind == "close":
            return None
        if kind == "reset":
            return self._reset(session, message)
        if kind == "step":
            return await self._step(session, message)
        return protocol.error(
            "bad_message", f"type {kind!r}: expected one of {list(protocol.MESSAGE_TYPES)}"
        )

    @staticmethod
    def _instruction(message: dict) -> str | None:
        text = message.get("instruction")
        if text is not None and (not isinstance(text, str) or not text.strip()):
            raise ValueError(f"instruction: expected a non-empty str or none, got {text!r}")
        return text

    def _reset(self, session: Session, message: dict) -> dict:
        seed = message.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
            return protocol.error(
                "bad_message", f"seed: expected an int in [0, 2**63), got {seed!r}"
            )
        try:
            instruction = self._instruction(message)
        except ValueError as err:
            return protocol.error("bad_message", str(err))
        session.reset(instruction, seed)
        return {"type": "reset", "session": session.id, "episode": session.episode}

    async def _step(self, session: Session, message: dict) -> dict:
        if not session.started:
            return protocol.error("no_episode", "step before reset: send reset to start an episode")
        try:
            instruction = self._instruction(message)
            observation = self.stepper.check(message.get("observation"))
        except ValueError as err:
            return protocol.error("bad_observation", str(err))
        if instruction is None and session.instruction is None:
            return protocol.error(
                "bad_observation", "instruction: none given at reset or in this step"
            )
        previous = session.instruction
        session.instruction = instruction or previous
        try:
            result, batch = await self.batcher.submit((session, observation))
        except Exception as err:  # the policy refused this row; the session is unchanged
            session.instruction = previous
            return protocol.error("step_failed", f"{type(err).__name__}: {err}")
        reply = {
            "type": "action",
            "action": result.action,
            "step": result.step,
            "replanned": result.replanned,
            "batch": batch,
            "forward_ms": result.forward_ms,
        }
        if message.get("chunk", False):
            reply["chunk"] = result.chunk
        return reply

    # -- the batched forward (run by the batcher) --------------------------------------------
    def _run(self, items) -> list[tuple[StepResult, int] | Exception]:
        sessions, observations = zip(*items, strict=True)
        try:
            return [(r, len(items)) for r in self.stepper.step(sessions, observations)]
        except Exception:
            if len(items) == 1:
                raise
        results: list[tuple[StepResult, int] | Exception] = []
        for session, observation in items:  # isolate the failing rows; the others go on
            try:
                results.append((self.stepper.step([session], [observation])[0], 1))
            except Exception as err:
                results.append(err)
        return results

    # -- the server ----------------------------------------------------------------------------
    async def _expire(self) -> None:
        period = min(1.0, self.store.idle_timeout_s / 4)
        while True:
            await asyncio.sleep(period)
            for session in self.store.idle():
                ws = self._connections.pop(session.id, None)
                self.store.close(session)
                log.info("session %s expired", session.id)
                if ws is not None:
                    reason = f"session expired: idle for more than {self.store.idle_timeout_s} s"
                    await ws.close(EXPIRED, reason)

    async def serve_forever(self, ready: Callable[[str], None] | None = None) -> None:
        """Serve until SIGINT / SIGTERM; ``ready(url)`` is called once listening (with the bound
        port, which the OS picks for ``port=0``)."""
        stop = asyncio.get_running_loop().create_future()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                asyncio.get_running_loop().add_signal_handler(sig, stop.cancel)
        async with (
            self.batcher,
            serve(
                self._handle,
                self.host,
                self.port,
                process_request=self._admit,
                max_size=protocol.MAX_MESSAGE_BYTES,
                compression=protocol.COMPRESSION,
            ) as server,
        ):
            expiry = asyncio.create_task(self._expire())
            port = next(iter(server.sockets)).getsockname()[1]
            if ready is not None:
                ready(f"ws://{self.host}:{port}")
            try:
                await stop
            except asyncio.CancelledError:
                pass
            finally:
                expiry.cancel()
