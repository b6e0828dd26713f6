"""The counting task: expert success, stage fields on constructed cases, and the need for memory."""

import numpy as np
import pytest

from recat_rl.envs.count import CountEnv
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


@pytest.mark.parametrize(("instruction", "scoops"), [(THREE, 3), (ONE, 1)])
def test_wrong_number_of_scoops_fails(env, instruction, scoops):
    """Replay the expert of another count in the two-scoop task (same seed, same layout)."""
    wrong = expert_trajectory(env, 6, options={"instruction": instruction})
    infos = replay_actions(env, 6, wrong.actions)
    last = infos[-1]
    assert last["scoops"] == scoops and last["flower_planted"] and last["tool_down"]
    assert last["count_target"] == 2 and not last["success"]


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
