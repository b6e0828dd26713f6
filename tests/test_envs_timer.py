"""The interval-timing task: expert waits, stage fields of early / late waits, need for memory."""

import numpy as np
import pytest

from recat_rl.envs.probes import MemorylessPolicy, expert_trajectory, features, replay_actions
from recat_rl.envs.timer import TimerEnv


def instruction(seconds: str) -> str:
    return f"put the pot on the stove, wait {seconds} seconds, then put the pepper in the pot"


@pytest.fixture(scope="module")
def env():
    env = TimerEnv(render_images=False)
    yield env
    env.close()


@pytest.fixture(scope="module")
def seen():
    env = TimerEnv(image_size=32)
    yield env
    env.close()


@pytest.mark.parametrize(
    ("seed", "seconds", "target"),
    [(0, "three", 3), (1, "2", 2), (2, "four", 4), (3, "eight", 8), (4, "10", 10)],
)
def test_expert_waits_the_instructed_time(env, seed, seconds, target):
    traj = expert_trajectory(env, seed, options={"instruction": instruction(seconds)})
    last = traj.infos[-1]
    assert last["success"] and last["pot_on_stove"] and last["pepper_in_pot"]
    assert last["wait_target"] == target and abs(last["wait_s"] - target) <= 0.1 * target


def _without_wait_steps(traj, n: int) -> list[np.ndarray]:
    wait = [t for t, label in enumerate(traj.labels) if label == "wait"]
    drop = set(wait[:n])
    return [a for t, a in enumerate(traj.actions) if t not in drop]


def _with_extra_wait_steps(traj, n: int) -> list[np.ndarray]:
    t = traj.labels.index("wait")
    return traj.actions[:t] + [traj.actions[t]] * n + traj.actions[t:]


def test_leaving_the_wait_early_fails(env):
    traj = expert_trajectory(env, 3)
    last = replay_actions(env, 3, _without_wait_steps(traj, 15))[-1]  # 1 s too early
    assert last["pepper_in_pot"] and last["left_wait"] and last["wait_early"]
    assert not last["wait_ok"] and not last["success"]
    assert abs(last["wait_s"] - 2.0) < 0.2


def test_waiting_too_long_fails(env):
    traj = expert_trajectory(env, 3)
    last = replay_actions(env, 3, _with_extra_wait_steps(traj, 15))[-1]
    assert last["pepper_in_pot"] and last["wait_late"] and not last["success"]


def test_the_scene_is_static_during_the_wait(seen):
    traj = expert_trajectory(seen, 4)
    wait = [t for t, label in enumerate(traj.labels) if label == "wait"]
    # the pot settles on the stove within 1 s (15 steps); from then on nothing changes
    views = np.stack([features(traj.observations[t + 1]) for t in wait[15:]])
    assert np.abs(views - views[0]).max() < 1e-6  # the same view early and at the end
    assert np.abs(traj.actions[wait[15] + 1] - traj.actions[wait[-1]]).max() == 0.0
    moves = np.stack(traj.actions[wait[-1] + 1 : wait[-1] + 8]) - traj.actions[wait[-1]]
    assert np.abs(moves).max() > 0.05  # ... yet at the end the expert moves on


def test_memoryless_replay_cannot_time(seen):
    traj = expert_trajectory(seen, 5)
    infos = MemorylessPolicy([traj]).rollout(seen, 5, max_steps=len(traj.actions) + 30)
    last = infos[-1]
    assert last["pot_on_stove"] and not last["success"]
    assert not last["left_wait"]  # every wait step looks like the first one: it never moves on


@pytest.mark.parametrize("seconds", [2, 3, 4])
def test_expert_waits_within_the_window_at_5_hz_in_jittered_scenes(seconds):
    """The study's setting: fewer, longer actions (the wait is 5 * T steps), a jittered scene."""
    env = TimerEnv(render_images=False, control_hz=5, layout_seed=0, layout_jitter=0.03)
    for seed in range(3):
        traj = expert_trajectory(env, seed, options={"instruction": instruction(str(seconds))})
        last = traj.infos[-1]
        assert last["success"] and last["wait_ok"]
        assert abs(last["wait_s"] - seconds) <= 0.1 * seconds + 1e-9
        assert len(traj.actions) <= env.max_steps / 1.5
    env.close()


@pytest.mark.parametrize(("hz", "seconds"), [(5, 8), (5, 3), (15, 3)])
def test_expert_takes_the_pot_off_after_the_instructed_wait(hz, seconds):
    """The CPU studies' variant: the wait, then the pot gripped where it stands and lifted."""
    env = TimerEnv(render_images=False, control_hz=hz, layout_seed=0, layout_jitter=0.03)
    for seed in range(3):
        options = {"instruction": TimerEnv.make_instruction(seconds, take_off=True)}
        traj = expert_trajectory(env, seed, options=options)
        last = traj.infos[-1]
        assert len(traj.actions) < env.max_steps  # the take-off ended the episode
        assert last["success"] and last["take_off"] and last["pot_taken_off"]
        assert not last["pepper_in_pot"] and abs(last["wait_s"] - seconds) <= 0.1 * seconds
    env.close()


def test_taking_the_pot_off_early_fails(env):
    options = {"instruction": TimerEnv.make_instruction(3, take_off=True)}
    traj = expert_trajectory(env, 3, options=options)
    last = replay_actions(env, 3, _without_wait_steps(traj, 15), options=options)[-1]
    assert last["pot_taken_off"] and last["wait_early"] and not last["success"]


def test_memoryless_replay_cannot_time_the_take_off(seen):
    options = {"instruction": TimerEnv.make_instruction(3, take_off=True)}
    traj = expert_trajectory(seen, 5, options=options)
    policy = MemorylessPolicy([traj])
    last = policy.rollout(seen, 5, max_steps=len(traj.actions) + 30, options=options)[-1]
    assert last["pot_on_stove"] and not last["left_wait"] and not last["success"]


@pytest.mark.parametrize(
    "text",
    [
        "put the pot on the stove, wait three seconds",
        "put the pot on the stove, wait three seconds, then put the pepper in the pot and take "
        "the pot off the stove",
    ],
)
def test_an_instruction_ends_with_the_pepper_or_the_take_off(env, text):
    with pytest.raises(ValueError, match="exactly one of them"):
        env.reset(seed=0, options={"instruction": text})


def test_held_start_grips_the_pot_where_it_rests_and_the_expert_times_the_wait():
    """The CPU studies' timer: the episode starts with the gripper closed on the pot where it
    rests, so the first pick is done and the wait is what is left to learn; the expert carries
    the pot to the stove, waits, takes it off, in fewer steps than the variant that picks it."""
    held = TimerEnv.make_instruction(8, take_off=True, held=True)
    env = TimerEnv(held, render_images=False, control_hz=5, layout_seed=0, layout_jitter=0.03)
    lengths = []
    for seed in range(3):
        _, info = env.reset(seed=seed)
        assert env.start_held and env.arm.held == env.pot and not info["pot_on_stove"]
        np.testing.assert_allclose(env.arm.grasp_point()[:2], env.pot_xy, atol=0.005)
        traj = expert_trajectory(env, seed)
        last = traj.infos[-1]
        assert last["success"] and last["pot_taken_off"] and abs(last["wait_s"] - 8) <= 0.8
        lengths.append(len(traj.actions))
    picking = TimerEnv.make_instruction(8, take_off=True)
    options = {"instruction": picking}
    assert max(lengths) < min(
        len(expert_trajectory(env, s, options=options).actions) for s in range(3)
    )
    env.reset(seed=0, options=options)  # the instruction switches the variant per reset
    assert not env.start_held and env.arm.held is None
    env.close()


def test_memoryless_replay_cannot_time_a_held_start(seen):
    """The held start removes the first pick, not the memory demand."""
    options = {"instruction": TimerEnv.make_instruction(3, take_off=True, held=True)}
    traj = expert_trajectory(seen, 5, options=options)
    policy = MemorylessPolicy([traj])
    last = policy.rollout(seen, 5, max_steps=len(traj.actions) + 30, options=options)[-1]
    assert last["pot_on_stove"] and not last["left_wait"] and not last["success"]
