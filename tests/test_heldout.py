"""Held-out evaluation: no evaluation rollout of a study starts where a demonstration started.

The start states are compared as what they are, not as seed numbers: the arm's joints and
gripper width at the first step (read from the stored demonstrations and from the evaluation
rollouts of ``run_episodes``) and the object positions of the scene (rebuilt on the real envs
through the same seeding paths, and checked to give those very first states).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from recat_rl.data.collect import run_expert_episode
from recat_rl.data.episodes import finished_episodes, read_episode
from recat_rl.envs import base_task, make_env
from recat_rl.evaluation.rollout import run_episodes
from recat_rl.study import EVAL_SEED, StudyConfig, collect_demos, run_study, study_seeds

LAYOUT = ("source_xy", "pot_xy", "pad_xy")


class FirstStates:
    """A TorchRL policy that holds the arm still and records each episode's first state."""

    def __init__(self) -> None:
        self.starts: list[np.ndarray] = []

    def __call__(self, td):
        state = td["observation", "state"]
        for row, init in zip(state.reshape(-1, 8), td["is_init"].reshape(-1), strict=True):
            if init:
                self.starts.append(row.numpy().copy())
        return td.set("action", state.clone())


def demo_starts(cfg: StudyConfig, task: str) -> list[np.ndarray]:
    """Arm state + layout at the start of every stored demonstration of the study."""
    root = collect_demos(cfg, task)
    seeds = study_seeds(cfg, task)["demonstration"]
    env = make_env(task, **{**cfg.env_options(task), "render_images": False})
    starts = []
    for index, seed in zip(finished_episodes(root), seeds, strict=True):
        stored = read_episode(root, index)[0]["observation", "state"].numpy()
        replay = run_expert_episode(env, seed)[0]["observation", "state"].numpy()
        np.testing.assert_allclose(replay, stored, atol=1e-6)  # the same start as recorded
        layout = [getattr(base_task(env), k) for k in LAYOUT]
        starts.append(np.concatenate([stored, *layout]))
    env.close()
    return starts


def eval_starts(cfg: StudyConfig, task: str) -> list[np.ndarray]:
    """Arm state + layout at the start of every evaluation rollout of the study."""
    options = {**cfg.env_options(task), "render_images": False}
    recorder = FirstStates()
    run_episodes(
        recorder,
        task,
        episodes=cfg.episodes,
        num_envs=1,
        seed=EVAL_SEED,
        env_options=options,
        max_steps=2,
    )
    assert len(recorder.starts) == cfg.episodes
    env = make_env(task, **options)
    starts = []
    for seed, first in zip(study_seeds(cfg, task)["evaluation"], recorder.starts, strict=True):
        state = env.reset(seed=seed)["observation", "state"].numpy()
        np.testing.assert_allclose(state, first, atol=1e-6)  # the rollout's start
        layout = [getattr(base_task(env), k) for k in LAYOUT]
        starts.append(np.concatenate([state, *layout]))
    env.close()
    return starts


def nearest(a: list[np.ndarray], b: list[np.ndarray], part: slice = slice(None)) -> float:
    """The smallest max-abs difference between a start of ``a`` and one of ``b`` (in ``part``:
    ``ARM`` the joints and width, ``OBJECTS`` the object positions)."""
    return min(float(np.abs(x[part] - y[part]).max()) for x in a for y in b)


ARM, OBJECTS = slice(0, 8), slice(8, None)


@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    return StudyConfig(
        out=str(tmp_path_factory.mktemp("heldout")),
        tasks=("count",),
        demos=3,
        episodes=3,
        image_size=16,
    )


def test_evaluation_starts_are_disjoint_from_demonstration_starts(cfg):
    demos, evals = demo_starts(cfg, "count"), eval_starts(cfg, "count")
    for part in (ARM, OBJECTS):  # the arm and the objects: by more than 1 mrad / 1 mm
        assert nearest(demos, evals, part) > 1e-3
        assert nearest(demos[:1], demos[1:], part) > 1e-3  # the demonstrations differ too
    seeds = study_seeds(cfg, "count")
    assert not set(seeds["demonstration"]) & set(seeds["evaluation"])


def test_without_jitter_every_start_is_the_same(tmp_path):
    """The check above can fail: a fixed scene (the former protocol) repeats the demos' start."""
    fixed = StudyConfig(
        out=str(tmp_path), tasks=("count",), demos=2, episodes=2, image_size=16, layout_jitter=0.0
    )
    assert nearest(demo_starts(fixed, "count"), eval_starts(fixed, "count")) < 1e-6


def test_overlapping_seeds_are_refused_before_training(tmp_path):
    cfg = StudyConfig(
        out=str(tmp_path),
        tasks=("count",),
        demos=2,
        episodes=2,
        image_size=16,
        seed=EVAL_SEED - 1,
        steps=1,
        batch_size=1,
        max_steps=4,
        videos=0,
    )
    with pytest.raises(ValueError, match="overlap the evaluation seeds"):
        run_study(cfg)
    assert not (tmp_path / "count" / "recat").exists()
    assert torch.is_tensor(read_episode(tmp_path / "count" / "demos", 0)["action"])
