"""Memory sessions: one per connected robot, bounded in number, expired when idle.

A :class:`Session` holds everything of one robot's episode that persists across its requests:
the policy's recurrent state (memory and action queue, one row, as the policy's primers lay it
out), the episode's instruction, the step counter, whether the next step starts the episode
(``is_init``), and its own noise generator with the noise its next chunk will be sampled from
(drawn ahead, replaced only once a chunk consumed it). Nothing is shared between sessions, so a
session's actions do not depend on which other sessions are batched with it.

:class:`SessionStore` bounds the number of sessions (``open`` raises :class:`ServerFullError`) and
lists those idle for longer than ``idle_timeout_s``.

Examples:
    >>> import torch
    >>> store = SessionStore(max_sessions=1, idle_timeout_s=60.0)
    >>> session = store.open({("memory", "h"): torch.zeros(2)}, noise_shape=(4, 2))
    >>> session.reset("pick up the cube", seed=0)
    >>> session.is_init, session.steps, session.noise.shape
    (True, 0, torch.Size([4, 2]))
    >>> store.open({}, noise_shape=(4, 2))
    Traceback (most recent call last):
    ...
    recat_rl.serving.session.ServerFullError: server full: 1 of 1 sessions in use
    >>> store.close(session); len(store)
    0
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
from tensordict.utils import NestedKey


class ServerFullError(RuntimeError):
    """Every session slot is taken."""


@dataclass(eq=False)
class Session:
    """One robot's memory session (see the module docstring)."""

    id: str
    initial_state: Mapping[NestedKey, torch.Tensor]
    noise_shape: tuple[int, ...]
    state: dict[NestedKey, torch.Tensor] | None = None
    instruction: str | None = None
    episode: int = 0
    steps: int = 0
    is_init: bool = True
    generator: torch.Generator = field(default_factory=torch.Generator)
    noise: torch.Tensor | None = None
    last_active: float = field(default_factory=time.monotonic)

    @property
    def started(self) -> bool:
        """Whether an episode was started with :meth:`reset`."""
        return self.state is not None

    def touch(self) -> None:
        """Mark the session active now (idle expiry counts from the last request)."""
        self.last_active = time.monotonic()

    def reset(self, instruction: str | None, seed: int) -> None:
        """Start a new episode: zero state, step 0, ``is_init`` set, the noise generator seeded
        with ``seed`` and the first chunk's noise drawn from it."""
        self.state = dict(self.initial_state)  # its tensors are never written in place
        self.instruction = instruction
        self.episode += 1
        self.steps = 0
        self.is_init = True
        self.generator.manual_seed(seed)
        self.draw_noise()

    def draw_noise(self) -> None:
        """Draw the noise of the next chunk from this session's generator."""
        self.noise = torch.randn(self.noise_shape, generator=self.generator)

    def advance(self, state: dict[NestedKey, torch.Tensor], replanned: bool) -> None:
        """Commit one step: the policy's next state; a consumed noise is replaced."""
        self.state = state
        self.steps += 1
        self.is_init = False
        if replanned:
            self.draw_noise()


class SessionStore:
    """At most ``max_sessions`` sessions; those idle for ``idle_timeout_s`` are expired."""

    def __init__(self, max_sessions: int, idle_timeout_s: float) -> None:
        if max_sessions < 1:
            raise ValueError(f"max_sessions: expected an int >= 1, got {max_sessions}")
        if not idle_timeout_s > 0:
            raise ValueError(f"idle_timeout_s: expected a positive number, got {idle_timeout_s}")
        self.max_sessions, self.idle_timeout_s = max_sessions, idle_timeout_s
        self._sessions: dict[str, Session] = {}
        self._ids = itertools.count(1)

    def __len__(self) -> int:
        return len(self._sessions)

    @property
    def full(self) -> bool:
        return len(self._sessions) >= self.max_sessions

    def open(
        self, initial_state: Mapping[NestedKey, torch.Tensor], noise_shape: tuple[int, ...]
    ) -> Session:
        """A new session (no episode started yet); :class:`ServerFullError` when all are taken."""
        if self.full:
            raise ServerFullError(
                f"server full: {len(self._sessions)} of {self.max_sessions} sessions in use"
            )
        session = Session(f"s{next(self._ids)}", initial_state, tuple(noise_shape))
        self._sessions[session.id] = session
        return session

    def close(self, session: Session) -> None:
        """Free the session's slot and state (closing twice is harmless)."""
        self._sessions.pop(session.id, None)
        session.state = session.noise = None

    def in_episode(self) -> int:
        """The number of sessions with a started episode (the batch a step can expect)."""
        return sum(s.started for s in self._sessions.values())

    def idle(self, now: float | None = None) -> list[Session]:
        """The sessions without a request for more than ``idle_timeout_s``."""
        now = time.monotonic() if now is None else now
        return [s for s in self._sessions.values() if now - s.last_active > self.idle_timeout_s]
