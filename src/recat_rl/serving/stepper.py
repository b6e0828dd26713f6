"""One batched policy step over memory sessions: each session a row with its own state.

:class:`SessionStepper` wraps a chunked policy (:class:`~recat_rl.modules.policy.ChunkedPolicy`:
``ReCATPolicy`` or ``DiffusionPolicy``). :meth:`SessionStepper.check` turns one wire
observation into tensors (every camera ``uint8 [3, S, S]``, the state ``float32 [d_p]``,
finite; anything else is a ``ValueError`` naming the field), so that a bad request is refused
before it meets other sessions. :meth:`SessionStepper.step` stacks ``n`` sessions into one
``[n]`` tensordict (observations, instruction, ``is_init`` per row, each row's recurrent state,
and each row's pre-drawn noise under ``("recat", "queue", "noise")``), runs the policy once in
sequential mode without autograd, and commits to every session its ``("next", state)`` row
(a session's state is a dict of tensors by state key).
Row ``i``'s result therefore depends only on session ``i`` (its state, observation and noise):
the same session gives the same actions alone or batched, up to the float rounding of batched
kernels. Nothing is committed when the forward raises. When the same sessions step again in
the same order (a lone robot, a steady fleet), the last batch's next state is this batch's input
as it is, without stacking rows (the policy writes its next state into new tensors, never into
its input).

Examples:
    >>> import numpy as np, torch
    >>> from recat_rl.modules.policy import ReCATPolicy
    >>> from recat_rl.serving.session import SessionStore
    >>> policy = ReCATPolicy.from_preset("tiny", cameras=("side",))
    >>> policy.set_normalization({"mean": torch.zeros(8), "std": torch.ones(8)})
    >>> stepper = SessionStepper(policy)
    >>> store = SessionStore(max_sessions=2, idle_timeout_s=60.0)
    >>> a, b = (store.open(stepper.initial_state(), stepper.noise_shape) for _ in range(2))
    >>> a.reset("pick up the cube", seed=0); b.reset("put it back", seed=1)
    >>> obs = {"image": {"side": np.zeros((3, 32, 32), np.uint8)},
    ...        "state": np.zeros(8, np.float32)}
    >>> out = stepper.step([a, b], [stepper.check(obs)] * 2)
    >>> out[0].action.shape, out[0].chunk.shape, out[0].replanned, a.steps
    ((8,), (16, 8), True, 1)
    >>> stepper.check({"image": {}, "state": np.zeros(8, np.float32)})
    Traceback (most recent call last):
    ...
    ValueError: observation: expected cameras ['side'], got []
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.modules import set_recurrent_mode

from recat_rl import keys
from recat_rl.modules.action_queue import QUEUE_NOISE, REPLANNED
from recat_rl.modules.policy import ChunkedPolicy
from recat_rl.serving.session import Session


@dataclass
class StepResult:
    """What one session's step gives: the action ``[d_a]``, the chunk being executed
    ``[K, d_a]``, whether it was sampled at this step, the session's step count after it, and
    the wall time (ms) of the batched policy call that produced it."""

    action: np.ndarray
    chunk: np.ndarray
    replanned: bool
    step: int
    forward_ms: float


@dataclass(frozen=True)
class _Batch:
    """The last step's batch: its sessions in order, the state rows committed to them (views of
    ``states``, the batch's next state by key) and the instructions it ran with."""

    sessions: tuple[Session, ...]
    rows: tuple[dict, ...]
    states: dict
    texts: tuple[str, ...]
    text_stack: NonTensorStack

    def continues(self, sessions: Sequence[Session]) -> bool:
        """Whether ``sessions`` are this batch's, in order, each still at the state this batch
        gave it (no reset since), so that ``states`` is their stacked state as it is."""
        return len(sessions) == len(self.sessions) and all(
            s is t and s.state is row
            for s, t, row in zip(sessions, self.sessions, self.rows, strict=True)
        )


class SessionStepper:
    """Batched steps of ``policy`` over sessions (see the module docstring)."""

    def __init__(self, policy: ChunkedPolicy) -> None:
        if not isinstance(policy, ChunkedPolicy):
            raise ValueError(
                f"policy: expected a ChunkedPolicy (ReCATPolicy, DiffusionPolicy), got "
                f"{type(policy).__name__}"
            )
        self.policy = policy.eval()
        self.device = next(policy.parameters()).device
        zero = TensorDict({}, [])
        for primer in policy.make_tensordict_primer():
            zero.update(primer.primers.zero())
        self._zero = dict(zero.items(include_nested=True, leaves_only=True))
        self.state_keys = list(self._zero)
        encoder = policy.encoder
        self.cameras = tuple(encoder.cameras)
        self.image_size = int(encoder.image_size)
        self.state_dim = int(encoder.state_dim)
        self.noise_shape = (policy.decoder.horizon, policy.decoder.action_dim)
        self._last: _Batch | None = None

    def spec(self) -> dict:
        """What a client needs to know to build observations (sent in the ``hello`` reply)."""
        horizon, action_dim = self.noise_shape
        return {
            "cameras": list(self.cameras),
            "image_shape": [3, self.image_size, self.image_size],
            "state_dim": self.state_dim,
            "action_dim": action_dim,
            "horizon": horizon,
            "execute": self.policy.queue.execute,
        }

    def initial_state(self) -> dict[tuple[str, ...], torch.Tensor]:
        """One row of the policy's state at an episode start (its primers' zeros), by key.
        Shared, never written: a step stacks the rows into new tensors."""
        return self._zero

    def check(self, observation: Mapping) -> dict:
        """The tensors of one wire observation, checked (``ValueError`` naming the field)."""
        if not isinstance(observation, Mapping):
            raise ValueError(
                f"observation: expected a map with 'image' and 'state', got {type(observation)}"
            )
        unknown = sorted(set(observation) - {"image", "state"})
        if unknown:
            raise ValueError(f"observation: unexpected fields {unknown}; expected image, state")
        images = observation.get("image", {})
        if not isinstance(images, Mapping) or sorted(images) != sorted(self.cameras):
            got = sorted(images) if isinstance(images, Mapping) else type(images).__name__
            raise ValueError(f"observation: expected cameras {sorted(self.cameras)}, got {got}")
        tensors = {keys.image(c): self._tensor(f"image.{c}", images[c]) for c in self.cameras}
        tensors[keys.STATE] = self._tensor("state", observation.get("state"))
        size, d_p = self.image_size, self.state_dim
        for c in self.cameras:  # what the encoder's camera_frames would refuse, and float frames
            image = tensors[keys.image(c)]
            if image.dtype != torch.uint8 or tuple(image.shape) != (3, size, size):
                raise ValueError(
                    f"{keys.image(c)}: expected a camera image [3, {size}, {size}] uint8, got "
                    f"{list(image.shape)} {image.dtype}"
                )
        state = tensors[keys.STATE]
        if state.dtype != torch.float32 or tuple(state.shape) != (d_p,):
            raise ValueError(
                f"{keys.STATE}: expected proprioception [{d_p}] float32, got "
                f"{list(state.shape)} {state.dtype}"
            )
        if not bool(torch.isfinite(state).all()):
            raise ValueError(f"{keys.STATE}: proprioception contains NaN or inf; expected finite")
        return tensors

    @staticmethod
    def _tensor(name: str, value) -> torch.Tensor:
        if not isinstance(value, np.ndarray):
            raise ValueError(f"observation.{name}: expected an array, got {type(value).__name__}")
        return torch.from_numpy(value.copy())

    @torch.no_grad()
    def step(self, sessions: Sequence[Session], observations: Sequence[dict]) -> list[StepResult]:
        """One policy step for every session (rows in order); commits their next states."""
        if len(sessions) != len(observations) or not sessions:
            raise ValueError(
                f"step: expected one observation per session, got {len(observations)} for "
                f"{len(sessions)} sessions"
            )
        for s in sessions:
            if not s.started or not s.instruction:
                raise ValueError(f"session {s.id}: no episode with an instruction; reset first")
        n, last = len(sessions), self._last
        if last is not None and last.continues(sessions):
            rows = dict(last.states)  # the same sessions again, in order: last batch's next state
        else:  # plain tensors per key: cheaper to stack and unbind than tensordicts, row by row
            rows = {k: torch.stack([s.state[k] for s in sessions]) for k in self.state_keys}
        rows |= {k: torch.stack([o[k] for o in observations]) for k in observations[0]}
        rows[keys.IS_INIT] = torch.tensor([[s.is_init] for s in sessions])
        rows[QUEUE_NOISE] = torch.stack([s.noise for s in sessions])
        td = TensorDict(rows, [n], device=self.device)
        texts = tuple(s.instruction for s in sessions)
        same_texts = last is not None and last.texts == texts
        text_stack = last.text_stack if same_texts else NonTensorStack(*texts)
        td.set(keys.INSTRUCTION, text_stack)
        tic = time.perf_counter()
        with set_recurrent_mode(False):
            out = self.policy(td)
        forward_ms = 1000 * (time.perf_counter() - tic)
        nxt = out.get("next")
        batch_states = {k: nxt.get(k).cpu() for k in self.state_keys}
        states = {k: v.unbind(0) for k, v in batch_states.items()}
        action, chunk = out.get(keys.ACTION).cpu(), out.get(keys.ACTION_CHUNK).cpu()
        replanned = out.get(REPLANNED).reshape(n).tolist()
        results, committed = [], []
        for i, session in enumerate(sessions):
            # views of the batch's next state, no copy: nothing writes them (the policy writes
            # new tensors); a batch is freed once all its rows moved on
            committed.append({k: v[i] for k, v in states.items()})
            session.advance(committed[-1], replanned[i])
            results.append(
                StepResult(
                    action[i].numpy(), chunk[i].numpy(), replanned[i], session.steps, forward_ms
                )
            )
        self._last = _Batch(tuple(sessions), tuple(committed), batch_states, texts, text_stack)
        return results
