"""Gymnasium-level rollouts for checking the tasks: expert trajectories, action replays, and
lookup policies that show how much history a task needs.

:class:`HistoryLookupPolicy` is the best a policy that sees a fixed window of frames can do
with the expert's data: at step ``t`` it forms the key of the frames ``t - (W - 1) s, ...,
t - s, t`` (``W = window``, ``s = stride``, the short-history baseline's view; the slots before
the episode start are marked as empty) and plays the expert action recorded at the first stored
step whose key is within ``tol`` of it in proprioception (max-abs: joint positions and width in
their units) and within ``pixel_tol`` in every pixel (in ``[0, 1]``; the default
:data:`PIXEL_TOL` is above the renderer's flicker of one grey level in a still scene, which
would otherwise tell the steps of a wait apart), else at the nearest one in that scale.
:class:`MemorylessPolicy` is the window of one frame. Where the same key precedes different
expert actions (after scoop 1 and scoop N; early and late in a wait; on the plate for two start
positions) it must pick one of them, and replaying it in closed loop fails the task; where the
window reaches back to what tells them apart, it succeeds: the task then asks for no more
memory than that window (``benchmarks/memory_demand.py``).

Examples:
    >>> from recat_rl.envs.count import CountEnv
    >>> env = CountEnv(render_images=False)
    >>> traj = expert_trajectory(env, seed=3)
    >>> traj.infos[-1]["success"], len(traj.actions) == len(traj.infos)
    (True, True)
    >>> env.close()
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from recat_rl.envs.experts import make_expert


@dataclass
class Trajectory:
    """Observations before each action, the actions, the infos after them, the expert phases."""

    observations: list[dict[str, Any]] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)


def features(obs: dict[str, Any]) -> np.ndarray:
    """A flat observation vector: proprioception, then every camera's pixels in ``[0, 1]``."""
    o = obs["observation"]
    images = [o["image"][c].reshape(-1) / 255.0 for c in sorted(o["image"])]
    return np.concatenate([o["proprio"].astype(np.float64), *images])


def expert_trajectory(
    env,
    seed: int,
    options: dict[str, Any] | None = None,
    max_steps: int | None = None,
    timing_noise: float = 0.15,
) -> Trajectory:
    """Run the scripted expert on ``env`` (a task env) from ``reset(seed, options)``
    (:func:`~recat_rl.envs.experts.make_expert`'s ``timing_noise``)."""
    obs, _ = env.reset(seed=seed, options=options)
    expert = make_expert(env, seed=seed, timing_noise=timing_noise)
    traj = Trajectory()
    for _ in range(max_steps or env.unwrapped.max_steps):
        action = expert.act()
        traj.observations.append(obs)
        traj.actions.append(action)
        traj.labels.append(expert.label)
        obs, _, terminated, truncated, info = env.step(action)
        traj.infos.append(info)
        if terminated or truncated:
            break
    return traj


def replay_actions(
    env, seed: int, actions: list[np.ndarray], options: dict[str, Any] | None = None
) -> list[dict[str, Any]]:
    """Replay recorded ``actions`` open loop from ``reset(seed, options)``; return the infos."""
    env.reset(seed=seed, options=options)
    infos = []
    for action in actions:
        _, _, terminated, truncated, info = env.step(action)
        infos.append(info)
        if terminated or truncated:
            break
    return infos


PIXEL_TOL = 1.5 / 255
"""the lookups' default pixel tolerance: above one grey level of flicker, below two"""
EMPTY = 1e3
"""The key entry that marks a window slot before the episode start (features are O(1))"""


class HistoryLookupPolicy:
    """Expert actions looked up by the last ``window`` frames at ``stride`` (module docstring).

    Examples:
        >>> from recat_rl.envs.count import CountEnv
        >>> env = CountEnv(render_images=False, control_hz=5)
        >>> demo = expert_trajectory(env, seed=8)
        >>> n = len(demo.actions) + 20
        >>> MemorylessPolicy([demo]).rollout(env, seed=8, max_steps=n)[-1]["scoops"]
        3
        >>> short = HistoryLookupPolicy([demo], window=8, stride=3)  # 4.2 s at 5 Hz
        >>> short.rollout(env, seed=8, max_steps=n)[-1]["success"]  # it sees scoop 1 from 2
        True
        >>> env.close()
    """

    def __init__(
        self,
        trajectories: list[Trajectory],
        window: int = 1,
        stride: int = 1,
        tol: float = 1e-3,
        pixel_tol: float = PIXEL_TOL,
    ) -> None:
        for name, value in (("window", window), ("stride", stride)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an int >= 1, got {value!r}")
        if not trajectories or not all(t.observations for t in trajectories):
            raise ValueError(
                "trajectories: expected at least one expert trajectory, each with observations "
                "(expert_trajectory), got "
                f"{[len(t.observations) for t in trajectories]} observations"
            )
        self.window, self.stride = window, stride
        first = trajectories[0].observations[0]
        proprio = first["observation"]["proprio"].size
        frame = np.full(features(first).size + 1, 1.0 / pixel_tol)  # + the slot's empty mark
        frame[:proprio] = frame[-1] = 1.0 / tol
        self.weights = np.tile(frame, window)  # a key entry matches where |difference| * w <= 1
        keys = []
        for traj in trajectories:
            frames = [features(o) for o in traj.observations]
            keys += [self.key(frames[: t + 1]) for t in range(len(frames))]
        self.keys = np.stack(keys)
        self.actions = np.stack([a for t in trajectories for a in t.actions])

    def key(self, frames: list[np.ndarray]) -> np.ndarray:
        """The key of the last of ``frames`` (the episode so far): its window, oldest first,
        each slot its frame's features and a 0, or ``EMPTY`` everywhere before the start."""
        t, parts = len(frames) - 1, []
        for lag in range((self.window - 1) * self.stride, -1, -self.stride):
            f = frames[t - lag] if t >= lag else np.full_like(frames[0], EMPTY)
            parts += [f, [0.0 if t >= lag else EMPTY]]
        return np.concatenate(parts)

    def act(self, frames: list[np.ndarray]) -> np.ndarray:
        dist = (np.abs(self.keys - self.key(frames)) * self.weights).max(axis=1)
        close = np.flatnonzero(dist <= 1.0)
        return self.actions[close[0] if close.size else int(np.argmin(dist))]

    def rollout(
        self,
        env,
        seed: int,
        options: dict[str, Any] | None = None,
        max_steps: int | None = None,
    ) -> list[dict]:
        """Closed-loop episode of this policy (at most ``max_steps``); returns the infos."""
        obs, _ = env.reset(seed=seed, options=options)
        frames, infos = [], []
        for _ in range(max_steps or env.unwrapped.max_steps):
            frames.append(features(obs))
            obs, _, terminated, truncated, info = env.step(self.act(frames))
            infos.append(info)
            if terminated or truncated:
                break
        return infos


class MemorylessPolicy(HistoryLookupPolicy):
    """Expert actions looked up by the current observation only (a window of one frame)."""

    def __init__(
        self, trajectories: list[Trajectory], tol: float = 1e-3, pixel_tol: float = PIXEL_TOL
    ) -> None:
        super().__init__(trajectories, window=1, stride=1, tol=tol, pixel_tol=pixel_tol)
