"""The Markovian control task: the expert succeeds, and so does a memoryless replay."""

import pytest

from recat_rl.envs.pick_place import PickPlaceEnv
from recat_rl.envs.probes import MemorylessPolicy, expert_trajectory


@pytest.fixture(scope="module")
def seen():
    env = PickPlaceEnv(image_size=32)
    yield env
    env.close()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_expert_places_the_cube(seen, seed):
    last = expert_trajectory(seen, seed).infos[-1]
    assert last["success"] and last["grasped"] and last["placed"]


def test_memoryless_replay_succeeds_without_memory(seen):
    traj = expert_trajectory(seen, 3)
    assert MemorylessPolicy([traj]).rollout(seen, 3)[-1]["success"]
