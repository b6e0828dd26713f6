"""The spatial-recall task: expert returns, the start is unmarked, a wrong return is detected."""

import numpy as np
import pytest

from recat_rl.envs.probes import MemorylessPolicy, expert_trajectory, features
from recat_rl.envs.recall import RecallEnv

PLATE = (0.5, -0.15)
STARTS = ((0.42, 0.15), (0.6, 0.2))


@pytest.fixture(scope="module")
def env():
    env = RecallEnv(render_images=False)
    yield env
    env.close()


@pytest.fixture(scope="module")
def seen():
    env = RecallEnv(image_size=32)
    yield env
    env.close()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_expert_returns_the_sponge(env, seed):
    traj = expert_trajectory(env, seed)
    last = traj.infos[-1]
    assert last["success"] and last["on_plate"] and last["returned_right"]
    assert 0.0 <= last["return_error"] < 0.01


@pytest.fixture(scope="module")
def two_starts(seen):
    return [expert_trajectory(seen, 9, options={"start_xy": s, "plate_xy": PLATE}) for s in STARTS]


def test_the_start_is_unmarked(two_starts):
    """Lifting the sponge off the plate looks the same for both starts; the next moves differ."""
    ends = [t.labels.index("decision") + t.labels.count("decision") for t in two_starts]
    a, b = (features(t.observations[e]) for t, e in zip(two_starts, ends, strict=True))
    assert np.abs(a - b).max() < 1e-6
    moves = [np.stack(t.actions[e : e + 12]) for t, e in zip(two_starts, ends, strict=True)]
    assert np.abs(moves[0] - moves[1]).max() > 0.1


def test_memoryless_replay_returns_to_the_wrong_place(seen, two_starts):
    policy = MemorylessPolicy(two_starts)  # demonstrations of start A first, then start B
    a = policy.rollout(seen, 9, options={"start_xy": STARTS[0], "plate_xy": PLATE})[-1]
    b = policy.rollout(seen, 9, options={"start_xy": STARTS[1], "plate_xy": PLATE})[-1]
    assert a["success"]
    assert b["on_plate"] and b["returned"] and b["returned_wrong"] and not b["success"]
    gap = np.linalg.norm(np.subtract(STARTS[0], STARTS[1]))
    assert abs(b["return_error"] - gap) < 0.01  # it brought the sponge to A's start


def test_expert_returns_the_sponge_at_5_hz_in_jittered_scenes():
    """The study's setting: the plate jitters by up to 3 cm, the sponge's start stays random."""
    env = RecallEnv(render_images=False, control_hz=5, layout_seed=0, layout_jitter=0.03)
    plates, starts = [], []
    for seed in range(3):
        traj = expert_trajectory(env, seed)
        assert traj.infos[-1]["success"] and len(traj.actions) <= env.max_steps / 1.5
        plates.append(env.plate_xy)
        starts.append(env.start_xy)
    env.close()
    assert 0 < np.ptp(plates, axis=0).max() <= 0.06  # jittered around one nominal plate
    assert np.ptp(starts, axis=0).max() > 0.06  # the memory cue is not confined to the jitter
