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


def test_with_cue_slots_the_start_is_one_of_a_few_places_and_memory_still_decides():
    """The CPU studies' recall: the sponge starts at one of three places of the nominal scene
    (chosen by the reset seed, not jittered), at the plate's spacing from it and each other."""
    env = RecallEnv(
        render_images=False, control_hz=5, layout_seed=0, layout_jitter=0.03, cue_slots=3
    )
    starts, plates = [], []
    for seed in range(12):
        env.reset(seed=seed)
        starts.append(tuple(env.start_xy))
        plates.append(env.plate_xy)
    places = sorted(set(starts))
    assert len(places) == 3  # every place is used, no other
    assert min(np.linalg.norm(np.subtract(a, b)) for a in places for b in places if a != b) >= 0.2
    assert (
        min(np.linalg.norm(np.subtract(s, p)) for s, p in zip(starts, plates, strict=True)) >= 0.17
    )
    env.reset(seed=5)
    again = tuple(env.start_xy)
    assert again == starts[5]  # the reset seed decides
    for seed in (starts.index(place) for place in places):
        assert expert_trajectory(env, seed).infos[-1]["success"]
    env.close()


@pytest.mark.parametrize("bad", [1, 7, 2.5, True])
def test_cue_slots_must_be_a_small_count(bad):
    with pytest.raises(ValueError, match="cue_slots: expected an int in"):
        RecallEnv(render_images=False, layout_seed=0, cue_slots=bad)


def test_cue_slots_need_a_nominal_scene():
    with pytest.raises(ValueError, match="give a layout_seed"):
        RecallEnv(render_images=False, cue_slots=3)


HELD = RecallEnv.make_instruction(held=True)


def test_held_start_grips_the_sponge_where_it_rests_and_the_expert_returns_it():
    """The CPU studies' recall: the episode starts with the gripper closed on the sponge at its
    start (one of three places), so the start is in the arm's own first pose; the expert lifts
    it, puts it on the plate and back, in fewer steps than the variant that picks it first."""
    env = RecallEnv(
        HELD, image_size=32, control_hz=5, layout_seed=0, layout_jitter=0.03, cue_slots=3
    )
    first, lengths = {}, []
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        assert env.arm.held == env.sponge and not info["on_plate"]
        np.testing.assert_allclose(env.arm.grasp_point()[:2], env.start_xy, atol=0.005)
        first[tuple(env.start_xy)] = obs["observation"]["proprio"]
        traj = expert_trajectory(env, seed)
        assert traj.infos[-1]["success"] and traj.infos[-1]["return_error"] < 0.01
        lengths.append(len(traj.actions))
    assert len(first) >= 2  # different places, different first poses
    a, b = list(first.values())[:2]
    assert np.abs(a - b).max() > 0.1
    picking = RecallEnv(
        render_images=False, control_hz=5, layout_seed=0, layout_jitter=0.03, cue_slots=3
    )
    assert max(lengths) < min(len(expert_trajectory(picking, s).actions) for s in range(3))
    picking.close()
    env.close()


def test_held_is_read_from_the_instruction():
    env = RecallEnv(HELD, render_images=False)
    assert env.start_held
    env.reset(seed=0, options={"instruction": RecallEnv.make_instruction()})
    assert not env.start_held and env.arm.held is None
    env.close()
