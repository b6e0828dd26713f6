"""Gymnasium-level rollouts for checking the tasks: expert trajectories, action replays, and a
memoryless policy that shows a task needs memory.

:class:`MemorylessPolicy` is the best a policy without memory can do with the expert's data:
it maps the current observation ``o`` (proprioception and camera images) to the expert action
recorded at the first stored step whose observation is within ``tol`` of ``o`` (max-abs over
the features: joint positions and width in their units, pixels in ``[0, 1]``), else at the
nearest one. Where the same observation precedes different expert actions (after scoop 1 and
scoop N; early and late in a wait; on the plate for two start positions) it must pick one of
them, and replaying it in closed loop fails the task.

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
    env, seed: int, options: dict[str, Any] | None = None, max_steps: int | None = None
) -> Trajectory:
    """Run the scripted expert on ``env`` (a task env) from ``reset(seed, options)``."""
    obs, _ = env.reset(seed=seed, options=options)
    expert = make_expert(env, seed=seed)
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


class MemorylessPolicy:
    """Expert actions looked up by the current observation only (see the module docstring)."""

    def __init__(self, trajectories: list[Trajectory], tol: float = 1e-3) -> None:
        self.keys = np.stack([features(o) for t in trajectories for o in t.observations])
        self.actions = np.stack([a for t in trajectories for a in t.actions])
        self.tol = tol

    def __call__(self, obs: dict[str, Any]) -> np.ndarray:
        dist = np.abs(self.keys - features(obs)).max(axis=1)
        close = np.flatnonzero(dist <= self.tol)
        index = close[0] if close.size else int(np.argmin(dist))
        return self.actions[index]

    def rollout(
        self,
        env,
        seed: int,
        options: dict[str, Any] | None = None,
        max_steps: int | None = None,
    ) -> list[dict]:
        """Closed-loop episode of this policy (at most ``max_steps``); returns the infos."""
        obs, _ = env.reset(seed=seed, options=options)
        infos = []
        for _ in range(max_steps or env.unwrapped.max_steps):
            obs, _, terminated, truncated, info = env.step(self(obs))
            infos.append(info)
            if terminated or truncated:
                break
        return infos
