"""``recat-rl serve``: serve a trained checkpoint to robots over websockets.

    recat-rl serve --checkpoint runs/count --host 127.0.0.1 --port 8000

One memory session per connected client, concurrent steps batched (see
:mod:`recat_rl.serving.server`). Binding beyond localhost needs ``--token`` (or
``$RECAT_RL_SERVE_TOKEN``). ``--port 0`` lets the OS pick a free port. Once listening it prints
one line ``recat-rl serve: listening on ws://HOST:PORT`` (flushed), then serves until SIGINT /
SIGTERM.

Examples:
    >>> main(["--checkpoint", "missing-run", "--host", "0.0.0.0"])
    2
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import os
import sys

import torch
import tyro

import recat_rl.baselines  # noqa: F401  (registers the baselines' families: their folders load)
from recat_rl.modules.policy import ChunkedPolicy
from recat_rl.serving import protocol
from recat_rl.serving.server import PolicyServer, is_loopback


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    """Serve a checkpoint."""

    checkpoint: str
    """a run folder (its latest checkpoint), a checkpoint step folder or a save_pretrained one"""
    host: str = "127.0.0.1"
    """address to bind (anything but localhost requires a token)"""
    port: int = 8000
    """TCP port (0: a free one, printed once listening)"""
    token: str | None = None
    """clients must send 'Authorization: Bearer <token>' (default: $RECAT_RL_SERVE_TOKEN)"""
    max_sessions: int = 16
    """connected clients at most; more are refused with HTTP 503"""
    idle_timeout_s: float = 60.0
    """a session without a request for this long is closed"""
    max_batch: int = 16
    """sessions per batched forward at most (1: one session at a time)"""
    max_wait_ms: float = 5.0
    """how long a step may wait for other sessions' steps to join its batch"""
    device: str = "cpu"
    threads: int | None = None
    """torch intra-op threads (default: torch's)"""
    ema: bool = True
    """use the EMA weights when the checkpoint has them"""


def run(config: ServeConfig) -> None:
    token = config.token or os.environ.get(protocol.TOKEN_ENV) or None
    if not is_loopback(config.host) and not token:  # before loading anything
        raise ValueError(
            f"--host {config.host}: binding beyond localhost requires a token (--token or "
            f"${protocol.TOKEN_ENV})"
        )
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    policy = ChunkedPolicy.from_pretrained(config.checkpoint, ema=config.ema)
    policy = policy.to(torch.device(config.device))
    server = PolicyServer(
        policy,
        host=config.host,
        port=config.port,
        token=token,
        max_sessions=config.max_sessions,
        idle_timeout_s=config.idle_timeout_s,
        max_batch=config.max_batch,
        max_wait_s=config.max_wait_ms / 1000,
    )

    def ready(url: str) -> None:
        print(f"recat-rl serve: listening on {url} ({policy.summary()})", flush=True)

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    asyncio.run(server.serve_forever(ready))


def main(argv: list[str] | None = None) -> int:
    config = tyro.cli(ServeConfig, args=argv, prog="recat-rl serve", description=__doc__)
    try:
        run(config)
    except (ValueError, FileNotFoundError, OSError) as err:  # CheckpointError is a ValueError
        print(f"recat-rl serve: {err}", file=sys.stderr)
        return 2
    return 0
