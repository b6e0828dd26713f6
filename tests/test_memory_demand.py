"""How much history the quick table's tasks ask for, at its 5 Hz: lookups over windows of frames.

A lookup over the short-history baseline's window (8 frames, 3 steps apart at 5 Hz) has what
two scoops' and recall's decisions need, so at this rate those two do not test memory against
that baseline. The quick table's three scoops and the timer's 8 s wait ask for more than the
window: with the experts' timing fixed, a lookup within it counts neither three scoops nor
times the take-off (``benchmarks/memory_demand.py`` writes the same comparison at 5 and 15 Hz).
"""

import pytest

from recat_rl.envs.count import SHORT_INSTRUCTION, CountEnv
from recat_rl.envs.probes import HistoryLookupPolicy, MemorylessPolicy, expert_trajectory
from recat_rl.envs.recall import RecallEnv
from recat_rl.envs.timer import TimerEnv
from recat_rl.study import COUNT_INSTRUCTION, PROFILES

STUDY = PROFILES["quick"]
SHORT = STUDY.policy_config("short_history").memory
PLATE, STARTS = (0.5, -0.15), ((0.42, 0.15), (0.6, 0.2))


def make(cls):
    return cls(image_size=32, control_hz=STUDY.control_hz, layout_seed=0)


def short_history(demos, **kw) -> HistoryLookupPolicy:
    return HistoryLookupPolicy(
        demos, window=SHORT.history_window, stride=SHORT.history_stride, **kw
    )


def test_the_study_short_history_spans_4_2_seconds():
    assert (SHORT.history_window, SHORT.history_stride, STUDY.control_hz) == (8, 3, 5.0)


def test_a_lookup_over_the_short_history_window_counts_two_scoops_not_three():
    """With the experts' timing fixed only what the window reaches back to tells the decisions
    over the pot apart: it does for two scoops, not for three."""
    env = make(CountEnv)
    for instruction, target in ((SHORT_INSTRUCTION, 2), (COUNT_INSTRUCTION, 3)):
        options = {"instruction": instruction}
        demo = expert_trajectory(env, 0, options=options, timing_noise=0.0)
        steps = len(demo.actions) + 30
        memoryless = MemorylessPolicy([demo]).rollout(env, 0, options, steps)[-1]
        short = short_history([demo]).rollout(env, 0, options, steps)[-1]
        assert not memoryless["success"] and memoryless["scoops"] > target
        assert short["success"] == (target == 2), (target, short["scoops"])
    env.close()


def test_a_lookup_over_the_short_history_window_returns_the_sponge():
    env = make(RecallEnv)
    scenes = [{"start_xy": s, "plate_xy": PLATE} for s in STARTS]
    demos = [expert_trajectory(env, 0, options=o) for o in scenes]  # start A first, then B
    memoryless = MemorylessPolicy(demos).rollout(env, 0, scenes[1])[-1]
    short = short_history(demos).rollout(env, 0, scenes[1])[-1]
    env.close()
    assert memoryless["returned_wrong"] and not memoryless["success"]  # back to A's start
    assert short["success"]


@pytest.mark.parametrize("pixel_tol", [None, 0.5 / 255])
def test_no_lookup_within_the_short_history_window_times_the_wait(pixel_tol):
    """The 8 s take-off fails with the default tolerance; a tolerance below the renderer's one
    grey level of flicker lets even 8 consecutive frames tell the wait's steps apart."""
    env = make(TimerEnv)
    options = {"instruction": STUDY.instructions["timer"][0]}
    demo = expert_trajectory(env, 0, options=options)
    kw = {} if pixel_tol is None else {"pixel_tol": pixel_tol}
    policy = HistoryLookupPolicy([demo], window=SHORT.history_window, stride=1, **kw)
    last = policy.rollout(env, 0, options, len(demo.actions) + 30)[-1]
    short = short_history([demo]).rollout(env, 0, options, len(demo.actions) + 30)[-1]
    env.close()
    assert last["pot_on_stove"] and short["pot_on_stove"]
    assert not short["success"]
    assert last["success"] == (pixel_tol is not None)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"window": 0}, "window: expected an int >= 1, got 0"),
        ({"stride": 2.5}, "stride: expected an int >= 1, got 2.5"),
        ({"trajectories": []}, "at least one expert trajectory"),
    ],
)
def test_a_lookup_refuses_bad_windows_and_no_demonstrations(kw, match):
    env = CountEnv(render_images=False, control_hz=STUDY.control_hz)
    demo = expert_trajectory(env, 0, max_steps=3)
    env.close()
    with pytest.raises(ValueError, match=match):
        HistoryLookupPolicy(**{"trajectories": [demo], **kw})
