"""make_env, specs, seeding and bad input of the Panda tasks."""

import pickle

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from recat_rl.envs import TASKS, TaskEnvFactory, make_env
from recat_rl.envs.count import CountEnv
from recat_rl.envs.robot import ACTION_HIGH, ACTION_LOW
from recat_rl.envs.timer import TimerEnv


@pytest.mark.parametrize("task", sorted(TASKS))
def test_make_env_passes_check_env_specs_with_vla_keys(task):
    env = make_env(task, image_size=16)
    check_env_specs(env)
    td = env.rollout(3)
    assert td["observation", "image", "side"].shape == (3, 3, 16, 16)
    assert td["observation", "image", "wrist"].dtype == torch.uint8
    assert td["observation", "state"].shape == (3, 8)
    assert td["action"].shape == (3, 8)
    assert td["is_init"][:, 0].tolist() == [True, False, False]
    assert td["next", "step_count"][:, 0].tolist() == [1, 2, 3]
    assert isinstance(td[0]["language_instruction"], str)
    for key in [*TASKS[task].load().stage_fields, "success"]:
        assert td["next", key].shape == (3, 1)
    env.close()


def test_batched_env_and_picklable_factory():
    factory = pickle.loads(pickle.dumps(TaskEnvFactory("pick_place", {"image_size": 16})))
    factory().close()
    env = make_env("pick_place", num_envs=2, serial=True, image_size=16)
    td = env.rollout(2)
    assert td.batch_size == (2, 2) and td["next", "placed"].shape == (2, 2, 1)
    env.close()


def test_unknown_task_lists_the_known_ones():
    with pytest.raises(ValueError, match=r"'count', 'pick_place', 'recall', 'timer'"):
        make_env("sorting")


@pytest.mark.parametrize(
    ("cls", "instruction", "match"),
    [
        (CountEnv, "transfer seven scoops of soil", "7 scoop"),
        (CountEnv, "transfer zero scoops of soil", "0 scoop"),
        (CountEnv, "transfer some scoops of soil", "'some' is not a number"),
        (CountEnv, "plant the flower", "no '<number> scoop"),
        (TimerEnv, "put the pot on the stove, wait 30 seconds", "30 second"),
    ],
)
def test_unsupported_instruction_is_a_clear_error(cls, instruction, match):
    with pytest.raises(ValueError, match=match):
        cls(instruction=instruction, render_images=False)
    env = cls(render_images=False)
    with pytest.raises(ValueError, match=match):  # also when switched at reset
        env.reset(seed=0, options={"instruction": instruction})
    env.close()


def test_out_of_range_actions_are_clipped_and_non_finite_rejected():
    env = CountEnv(render_images=False)
    env.reset(seed=0)
    for action in (np.full(8, 1e6, np.float32), np.full(8, -1e6, np.float32)):
        for _ in range(10):
            obs, *_ = env.step(action)
        state = obs["observation"]["proprio"]
        assert np.isfinite(state).all()
        assert (state >= ACTION_LOW - 1e-5).all() and (state <= ACTION_HIGH + 1e-5).all()
    np.testing.assert_allclose(env.arm.commanded, ACTION_LOW)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(8, np.nan, np.float32))
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        env.step(np.zeros(7, np.float32))
    with pytest.raises(ValueError, match="unknown keys"):
        env.reset(seed=0, options={"pot_xyz": (0.5, 0.0)})
    env.close()


def test_rendering_is_deterministic_under_a_seed():
    env = CountEnv(image_size=24)
    first, _ = env.reset(seed=11)
    action = env.arm.commanded + np.array([0.2, 0.1, 0, -0.1, 0, 0.1, 0, 0], np.float32)
    after_first = env.step(action)[0]
    again, _ = env.reset(seed=11)
    after_again = env.step(action)[0]
    other, _ = env.reset(seed=12)
    for a, b in ((first, again), (after_first, after_again)):
        for cam in ("side", "wrist"):
            np.testing.assert_array_equal(
                a["observation"]["image"][cam], b["observation"]["image"][cam]
            )
    assert not np.array_equal(
        first["observation"]["image"]["side"], other["observation"]["image"]["side"]
    )
    env.close()


def test_parallel_env_runs_in_worker_processes():
    env = make_env("count", num_envs=2, image_size=16, render_images=False)
    env.set_seed(0)
    td = env.rollout(2)
    assert td.batch_size == (2, 2) and td["next", "scoops"].shape == (2, 2, 1)
    assert td["language_instruction"][0][0].startswith("transfer two scoops")
    env.close()


@pytest.mark.parametrize("task", ["count", "timer", "pick_place"])
def test_layout_seed_fixes_the_scene(task):
    names = {"count": "pot_xy", "timer": "stove_xy", "pick_place": "cube_xy"}
    env = gym.make(TASKS[task].gym_id, render_images=False, layout_seed=3).unwrapped
    try:
        xy = []
        for seed in range(3):
            env.reset(seed=seed)
            xy.append(getattr(env, names[task]).tolist())
        assert xy[0] == xy[1] == xy[2]
        free = gym.make(TASKS[task].gym_id, render_images=False).unwrapped
        free.reset(seed=0)
        first = getattr(free, names[task]).tolist()
        free.reset(seed=1)
        assert getattr(free, names[task]).tolist() != first  # random scenes without it
        free.close()
    finally:
        env.close()


def test_layout_seed_keeps_the_recall_cue_random_and_clear_of_the_plate():
    from recat_rl.envs.recall import RecallEnv

    env = RecallEnv(render_images=False, layout_seed=0)
    starts, plates = [], []
    for seed in range(6):
        env.reset(seed=seed)
        starts.append(tuple(env.start_xy))
        plates.append(tuple(env.plate_xy))
        assert np.linalg.norm(env.start_xy - env.plate_xy) >= 0.2
    env.close()
    assert len(set(plates)) == 1 and len(set(starts)) == 6
    with pytest.raises(ValueError, match="layout_seed"):
        RecallEnv(render_images=False, layout_seed=-1)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_the_first_observation_shows_the_arm_at_its_start_posture(task):
    """Reset lets the objects settle for one control period with the arm held where it was put:
    the first proprio is the start posture (before, the arm sagged under gravity by up to 0.9
    rad per joint in that period, then snapped back at the first step)."""
    env = gym.make(TASKS[task].gym_id, render_images=False, layout_seed=0, layout_jitter=0.03)
    try:
        obs, _ = env.reset(seed=1)
        arm = env.unwrapped.arm
        np.testing.assert_allclose(obs["observation"]["proprio"][:7], arm._q, atol=1e-5)
        np.testing.assert_allclose(arm.joints(), env.unwrapped.home, atol=1e-5)
    finally:
        env.close()
