"""The counting task: expert success, stage fields on constructed cases, and the need for memory."""

import numpy as np
import pytest

from recat_rl.envs.count import SHORT_INSTRUCTION, TOOL_HALF, CountEnv
from recat_rl.envs.probes import MemorylessPolicy, expert_trajectory, features, replay_actions

THREE = "transfer three scoops of soil into the pot, then put the scoop down and plant the flower"
ONE = "transfer one scoop of soil into the pot, then put the scoop down and plant the flower"


@pytest.fixture(scope="module")
def env():
    env = CountEnv(render_images=False)
    yield env
    env.close()


@pytest.fixture(scope="module")
def seen():
    """A rendered 32x32 env: observations include both cameras."""
    env = CountEnv(image_size=32)
    yield env
    env.close()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_expert_succeeds_with_exactly_two_scoops(env, seed):
    traj = expert_trajectory(env, seed)
    last = traj.infos[-1]
    assert last["success"] and last["scoops"] == 2 and last["tool_down"] and last["flower_planted"]
    assert [i["scoops"] for i in traj.infos] == sorted(i["scoops"] for i in traj.infos)


def test_expert_follows_the_instructed_count(env):
    traj = expert_trajectory(env, 4, options={"instruction": THREE})
    assert traj.infos[-1]["success"] and traj.infos[-1]["scoops"] == 3
    assert traj.infos[-1]["count_target"] == 3


def test_scoop_durations_vary(env):
    traj = expert_trajectory(env, 5, options={"instruction": THREE})
    changes = np.flatnonzero(np.diff([i["scoops"] for i in traj.infos])) + 1
    durations = np.diff(np.concatenate([[0], changes]))
    assert len(durations) == 3 and len(set(durations.tolist())) > 1


def test_one_scoop_too_few_fails_after_the_last_stage(env):
    """Replay the one-scoop expert in the two-scoop task (same seed, same layout)."""
    wrong = expert_trajectory(env, 6, options={"instruction": ONE})
    infos = replay_actions(env, 6, wrong.actions)
    last = infos[-1]
    assert last["scoops"] == 1 and last["flower_planted"] and last["tool_down"]
    assert last["count_target"] == 2 and not last["success"]


def test_a_scoop_beyond_the_count_ends_the_episode(env):
    """Replaying the three-scoop expert in the two-scoop task stops at the third scoop."""
    wrong = expert_trajectory(env, 6, options={"instruction": THREE})
    infos = replay_actions(env, 6, wrong.actions)
    assert [i["scoops"] for i in infos].index(3) == len(infos) - 1  # terminal at scoop 3
    assert not infos[-1]["success"] and not infos[-1]["tool_down"]


@pytest.mark.parametrize("hz", [15.0, 5.0])
def test_the_short_task_ends_with_the_scoop_down_at_any_control_rate(hz):
    """Without the flower (the CPU demo's task), at 15 and 5 Hz, with a jittered scene."""
    env = CountEnv(
        SHORT_INSTRUCTION, render_images=False, control_hz=hz, layout_seed=0, layout_jitter=0.03
    )
    traj = expert_trajectory(env, 3)
    last = traj.infos[-1]
    assert last["success"] and last["scoops"] == 2 and last["tool_down"]
    assert not last["flower_planted"] and not last["plant_flower"] and env.flower is None
    assert len(traj.actions) <= env.max_steps / 2  # the limit is about twice the expert's time
    env.close()


def test_a_dip_halfway_down_counts_and_a_hover_does_not(env):
    """The scoop counts on a clear dip (the tip 10 cm over the bin, then 13 cm over the pot,
    halfway down from the expert's hover; the expert goes to 4.5 cm and 9 cm)."""
    env.reset(seed=0)
    place = env.arm.commanded.copy()
    for xy, z, scoops in [
        (env.source_xy, 0.17, 0),  # hovering over the bin: no fill
        (env.pot_xy, 0.13, 0),  # a dip into the pot before any fill
        (env.source_xy, 0.10, 0),  # a dip into the bin fills...
        (env.pot_xy, 0.20, 0),  # ...a hover over the pot does not count
        (env.pot_xy, 0.13, 1),  # ...a dip into the pot does
    ]:
        target = env.arm.solve_ik(np.array([*xy, z + TOOL_HALF[2]]))
        place[:7] = target
        for _ in range(30):
            _, _, terminated, _, info = env.step(place)
        assert info["scoops"] == scoops and not terminated


def test_same_observation_precedes_different_actions(seen):
    """The decision pose after scoop 1 and after scoop 2 looks the same; the next moves differ."""
    traj = expert_trajectory(seen, 7)
    ends = [
        t
        for t in range(len(traj.labels) - 1)
        if traj.labels[t] == "decision" and traj.labels[t + 1] != "decision"
    ]
    assert len(ends) == 2
    first, second = (features(traj.observations[t + 1]) for t in ends)
    assert np.abs(first - second).max() < 1e-6
    after_first = np.stack(traj.actions[ends[0] + 1 : ends[0] + 12])
    after_second = np.stack(traj.actions[ends[1] + 1 : ends[1] + 12])
    assert np.abs(after_first - after_second).max() > 0.1


def test_memoryless_replay_cannot_count(seen):
    traj = expert_trajectory(seen, 8)
    infos = MemorylessPolicy([traj]).rollout(seen, 8, max_steps=len(traj.actions))
    assert not infos[-1]["success"]
    assert infos[-1]["scoops"] > 2  # it keeps scooping: the view after scoop 2 = after scoop 1
