"""Evaluation: metrics against known values, real rollouts (expert, stateful and random
policies, ParallelEnv with partial resets), aggregation, eval_info.json, tables, plot, video."""

from __future__ import annotations

import json
import math
import os

import imageio.v2 as imageio
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs import TensorDictPrimer

from recat_rl.envs import make_env
from recat_rl.envs.camera import render_image
from recat_rl.envs.torchrl_env import base_task
from recat_rl.evaluation import (
    EpisodeResult,
    ExpertPolicy,
    aggregate,
    evaluate,
    joint_sparc,
    latency_stats,
    markdown_table,
    plot_stages,
    run_episodes,
    sparc,
    stage_fields,
    summary_table,
    wilson_interval,
    write_eval_info,
    write_video,
)
from recat_rl.evaluation.expert import task_envs

FAST = {"image_size": 16, "render_images": False}


def min_jerk(u: np.ndarray) -> np.ndarray:
    """Speed of a unit minimum-jerk movement, ``30 u^2 (1 - u)^2`` on [0, 1], 0 outside."""
    return np.where((u >= 0) & (u <= 1), 30 * u**2 * (1 - u) ** 2, 0.0)


# -- metrics ---------------------------------------------------------------------------------


def test_wilson_interval_known_values():
    # by hand, z = 1.959964: 0/20 -> [0, 2 c], c = (z^2/40) / (1 + z^2/20) = 0.080563;
    # 10/20 -> 0.5 -/+ z sqrt(0.0125 + z^2/1600) / (1 + z^2/20) = 0.5 -/+ 0.200702
    assert wilson_interval(0, 20) == (0.0, pytest.approx(0.161125, abs=1e-6))
    assert wilson_interval(10, 20) == pytest.approx((0.299298, 0.700702), abs=1e-6)
    assert wilson_interval(20, 20) == (pytest.approx(0.838875, abs=1e-6), 1.0)
    # the paper: X-VLA-H 5 of 60 -> 8.3% [3.6%, 18.1%]; best ReCAT 40 of 60 -> [54.1%, 77.3%]
    assert [round(100 * x, 1) for x in wilson_interval(5, 60)] == [3.6, 18.1]
    assert [round(100 * x, 1) for x in wilson_interval(40, 60)] == [54.1, 77.3]
    low90, high90 = wilson_interval(10, 20, confidence=0.9)
    assert 0.299298 < low90 < 0.5 < high90 < 0.700702
    for bad in [(0, 0), (21, 20), (-1, 20), (True, 20), (1.0, 20)]:
        with pytest.raises(ValueError):
            wilson_interval(*bad)
    with pytest.raises(ValueError, match="confidence"):
        wilson_interval(1, 2, confidence=1.0)


def test_sparc_minimum_jerk_and_noise():
    # the reference example of Balasubramanian et al.'s implementation: -1.41403
    t = np.arange(-1, 1, 0.01)
    assert sparc(np.exp(-5 * t**2), 0.01) == pytest.approx(-1.41403, abs=1e-5)
    # minimum jerk: -1.406 whatever the duration, amplitude and sampling rate
    for duration, hz, amplitude in [(1.0, 100.0, 1.0), (2.0, 15.0, 0.3), (0.5, 200.0, 5.0)]:
        n = int(duration * hz) + 1
        speed = amplitude * min_jerk(np.linspace(0, 1, n)) / duration
        assert sparc(speed, 1 / hz) == pytest.approx(-1.406, abs=0.01)
    smooth = min_jerk(np.linspace(0, 1, 31))
    # "about -1.6" is the value with a 1% amplitude threshold
    assert sparc(smooth, 1 / 15, amplitude_threshold=0.01) == pytest.approx(-1.64, abs=0.01)
    rng = np.random.default_rng(0)
    for _ in range(5):
        noisy = np.abs(smooth + rng.normal(0.0, 0.3, smooth.shape))
        assert sparc(noisy, 1 / 15) < sparc(smooth, 1 / 15) - 0.2
    t = np.linspace(0, 1, 201)
    two = min_jerk(2 * t) + min_jerk(2 * t - 1)
    assert sparc(two, 0.005) < sparc(min_jerk(t), 0.005) - 0.5
    with pytest.raises(ValueError, match="all zeros"):
        sparc(np.zeros(10), 0.1)
    with pytest.raises(ValueError, match="speed"):
        sparc(np.ones((3, 2)), 0.1)
    with pytest.raises(ValueError, match="dt"):
        sparc(smooth, 0.0)


def test_joint_sparc_mean_over_moving_joints():
    t = np.linspace(0, 1, 101)
    smooth, two = min_jerk(t), min_jerk(2 * t) + min_jerk(2 * t - 1)
    v = np.stack([smooth, -two, np.zeros_like(t)], axis=1)  # joint 2 never moves
    expected = (sparc(smooth, 0.01) + sparc(two, 0.01)) / 2
    assert joint_sparc(v, 0.01) == pytest.approx(expected)
    assert math.isnan(joint_sparc(np.zeros((10, 7)), 0.1))
    with pytest.raises(ValueError, match=r"\[T, J\]"):
        joint_sparc(np.ones(10), 0.1)


def test_latency_stats():
    stats = latency_stats([0.010, 0.020, 0.030, 0.040, 0.100])
    assert stats["median_ms"] == pytest.approx(30.0)
    assert stats["p95_ms"] == pytest.approx(88.0)  # linear between 40 and 100 at 0.95 * 4 = 3.8
    assert stats["mean_ms"] == pytest.approx(40.0)
    assert stats["rate_hz"] == pytest.approx(1000 / 30)
    assert stats["calls"] == 5
    for bad in [[], [0.1, -0.1], [math.nan]]:
        with pytest.raises(ValueError, match="seconds"):
            latency_stats(bad)


# -- rollouts -------------------------------------------------------------------------------


def _outcome(r: EpisodeResult) -> tuple:
    return (r.episode, r.seed, r.success, r.stages, r.length, r.terminated, r.sparc)


def test_expert_rollouts_on_count():
    results = run_episodes(
        ExpertPolicy(), "count", episodes=3, num_envs=1, seed=10, env_options=FAST
    )
    assert [r.seed for r in results] == [10, 11, 12]
    assert [r.episode for r in results] == [0, 1, 2]
    for r in results:
        assert r.task == "count" and r.success and r.terminated and not r.truncated
        assert set(r.stages) == set(stage_fields("count"))
        assert r.stages["scoops"] == r.stages["count_target"] == 2
        assert r.stages["tool_down"] is True and r.stages["flower_planted"] is True
        assert len(r.latency_s) == r.length > 100
        assert -10.0 < r.sparc < -1.0  # segmented multi-phase motion: well below one movement
        assert r.instruction.startswith("transfer two scoops")
        assert r.memory_kind == "rss" and r.peak_memory_mb > 50
        assert r.frames is None
    assert len({r.length for r in results}) == 3  # randomized starts and expert speeds
    # the same seed gives the same episodes, also batched (in-process sub-envs for the expert)
    again = run_episodes(
        ExpertPolicy(), "count", episodes=3, num_envs=2, seed=10, serial=True, env_options=FAST
    )
    assert [_outcome(r) for r in again] == [_outcome(r) for r in results]
    other = run_episodes(ExpertPolicy(), "count", episodes=1, num_envs=1, seed=13, env_options=FAST)
    assert other[0].length not in {r.length for r in results}


class StepCounter(TensorDictModuleBase):
    """A stateful policy with a primer: counts its steps in ``"steps"``, holds the arm still."""

    def __init__(self) -> None:
        super().__init__()
        self.in_keys = [("observation", "state"), "steps"]
        self.out_keys = ["action", ("next", "steps")]
        self.seen: list[list[float]] = []
        self.shapes: list[torch.Size] = []

    def make_tensordict_primer(self) -> TensorDictPrimer:
        return TensorDictPrimer({"steps": Unbounded((1,))}, expand_specs=True)

    def forward(self, td):
        self.seen.append(td["steps"].reshape(-1).tolist())
        self.shapes.append(td.batch_size)
        td["action"] = td["observation", "state"].clone()
        td["next", "steps"] = td["steps"] + 1
        return td


def test_parallel_rollouts_partial_resets_primers_and_frames():
    policy = StepCounter()
    results = run_episodes(
        policy,
        "count",
        episodes=3,
        num_envs=2,
        max_steps=4,
        record_video=3,
        video_size=32,
        env_options={"image_size": 16},
    )
    assert [(r.seed, r.length, r.truncated, r.success) for r in results] == [
        (0, 4, True, False),
        (1, 4, True, False),
        (2, 4, True, False),
    ]
    # row 0 runs episodes 0 then 2 (its primer state is reset), row 1 idles after episode 1
    assert [row[0] for row in policy.seen] == [0, 1, 2, 3, 0, 1, 2, 3]
    assert [row[1] for row in policy.seen] == [0, 1, 2, 3, 4, 4, 4, 4]
    assert all(r.frames.shape == (5, 32, 32, 3) and r.frames.dtype == np.uint8 for r in results)
    assert all(len(r.latency_s) == 4 for r in results)
    assert math.isnan(results[0].sparc)  # the arm holds still: no joint moved
    # episode 2 started on a reset worker, from the same layout as a fresh env seeded with 2
    single = make_env("count", image_size=16)
    single.reset(seed=2)
    first = render_image(base_task(single).client, 32).transpose(1, 2, 0)
    single.close()
    assert np.array_equal(results[2].frames[0], first)
    assert not np.array_equal(results[0].frames[0], results[1].frames[0])


def test_single_env_policy_sees_one_row_and_its_primer_resets():
    policy = StepCounter()
    results = run_episodes(
        policy, "pick_place", episodes=2, num_envs=1, max_steps=3, env_options=FAST
    )
    assert [(r.seed, r.length) for r in results] == [(0, 3), (1, 3)]
    assert policy.shapes == [torch.Size([1])] * 6
    assert [row[0] for row in policy.seen] == [0, 1, 2, 0, 1, 2]


def test_random_policy_is_seeded_and_leaves_the_global_rng_alone():
    noise = TensorDictModule(
        lambda s: s + 0.2 * torch.randn_like(s), [("observation", "state")], ["action"]
    )
    state = torch.get_rng_state()
    a = run_episodes(noise, "pick_place", episodes=2, num_envs=1, max_steps=5, env_options=FAST)
    assert torch.equal(torch.get_rng_state(), state)
    b = run_episodes(noise, "pick_place", episodes=2, num_envs=1, max_steps=5, env_options=FAST)
    c = run_episodes(
        noise, "pick_place", episodes=2, num_envs=1, max_steps=5, seed=1, env_options=FAST
    )
    assert all(math.isfinite(r.sparc) for r in a)
    assert [r.sparc for r in a] == [r.sparc for r in b]
    assert c[0].seed == 1 and c[0].sparc != a[1].sparc  # same layout, other noise


def test_run_episodes_bad_input():
    still = TensorDictModule(lambda s: s.clone(), [("observation", "state")], ["action"])
    cases = [
        (dict(episodes=0), "episodes"),
        (dict(num_envs=0), "num_envs"),
        (dict(episodes=2, record_video=3), "record_video"),
        (dict(env_options={"seed": 3}), "seed"),
        (dict(max_steps=3, env_options={"max_steps": 4}), "max_steps"),
        (dict(max_steps=0), "max_steps"),
    ]
    for kwargs, match in cases:
        with pytest.raises(ValueError, match=match):
            run_episodes(still, "count", **kwargs)
    with pytest.raises(ValueError, match="unknown task"):
        run_episodes(still, "sorting")
    env = make_env("count", num_envs=2, **FAST)  # a ParallelEnv: workers start lazily
    with pytest.raises(ValueError, match="serial=True"):
        task_envs(env)
    env.close(raise_if_closed=False)  # never started
    with pytest.raises(ValueError, match="bind_env"):
        ExpertPolicy()(TensorDict({"is_init": torch.ones(1, dtype=torch.bool)}))


# -- aggregation and artefacts ------------------------------------------------------------


def _count(i: int, scoops: int, success: bool, sparc_value: float = -3.0) -> EpisodeResult:
    stages = {"scoops": scoops, "tool_down": success, "flower_planted": success, "count_target": 2}
    return EpisodeResult(
        "count",
        i,
        i,
        success,
        stages,
        100,
        True,
        False,
        sparc_value,
        "transfer two scoops",
        300.0 + i,
        "rss",
        [0.01 * (i + 1)] * 10,
    )


def _timer(i: int, wait: str, success: bool) -> EpisodeResult:
    stages = {
        "pot_on_stove": True, "wait_s": 3.0, "left_wait": True, "wait_early": wait == "early",
        "wait_late": wait == "late", "wait_ok": wait == "ok", "pepper_in_pot": success,
        "wait_target": 3.0,
    }  # fmt: skip
    return EpisodeResult(
        "timer",
        i,
        i,
        success,
        stages,
        80,
        True,
        False,
        math.nan,
        "put the pot",
        350.0,
        "rss",
        [0.02] * 5,
    )


def _results() -> list[EpisodeResult]:
    count = [_count(0, 1, False), _count(1, 2, True), _count(2, 2, True), _count(3, 3, False)]
    timer = [_timer(0, "ok", True), _timer(1, "early", False)]
    return count + timer


def test_aggregate_stagewise_counts_and_average():
    policy = torch.nn.Linear(3, 2)
    agg = aggregate(_results(), policy=policy)
    count, timer = agg["tasks"]["count"], agg["tasks"]["timer"]
    assert (count["episodes"], count["successes"], count["success_rate"]) == (4, 2, 0.5)
    assert count["success_ci"] == list(wilson_interval(2, 4))
    assert {k: v["count"] for k, v in count["stages"].items()} == {
        "scoops_none": 0,
        "scoops_under": 1,
        "scoops_exact": 2,
        "scoops_over": 1,
        "tool_down": 2,
        "flower_planted": 2,
        "success": 2,
    }
    assert [v["label"] for v in count["stages"].values()][:4] == [
        "0 scoops",
        "1 scoop",
        "2 scoops",
        "3 or more",
    ]
    assert list(timer["stages"]) == [
        "pot_on_stove", "wait_early", "wait_late", "wait_ok", "pepper_in_pot", "success",
    ]  # fmt: skip
    assert timer["stages"]["wait_early"]["rate"] == 0.5
    assert timer["stages"]["wait_ok"]["label"] == "≈3 s wait"
    assert agg["average"]["success_rate"] == pytest.approx((0.5 + 0.5) / 2)
    assert agg["average"]["pooled_success_ci"] == list(wilson_interval(3, 6))
    assert agg["parameters"] == {"total": 8, "trainable": 8}
    assert agg["sparc"] == {"mean": -3.0, "episodes": 4}  # the timer's nan SPARC is left out
    assert timer["sparc"] is None
    assert agg["peak_memory"] == {"megabytes": 350.0, "kind": "rss"}  # the largest
    assert agg["latency"]["calls"] == 4 * 10 + 2 * 5
    assert agg["latency"]["median_ms"] == pytest.approx(20.0)

    class Counted:
        def num_parameters(self):
            return 374, 142

    assert aggregate(_results(), policy=Counted())["parameters"] == {"total": 374, "trainable": 142}
    assert aggregate(_results())["parameters"] is None
    with pytest.raises(ValueError, match="results"):
        aggregate([])


def test_eval_info_schema_and_atomic_write(tmp_path):
    results = _results()
    agg = aggregate(results)
    path = write_eval_info(tmp_path / "eval_info.json", results, agg)
    assert os.listdir(tmp_path) == ["eval_info.json"]  # no temp file left
    info = json.loads(path.read_text())
    assert set(info) == {"schema_version", "per_episode", "aggregated"}
    assert info["schema_version"] == 1 and len(info["per_episode"]) == len(results)
    keys = {
        "task", "episode", "seed", "success", "stages", "length", "terminated", "truncated",
        "sparc", "instruction", "latency_median_ms", "latency_p95_ms", "peak_memory_mb",
        "memory_kind", "video",
    }  # fmt: skip
    for entry in info["per_episode"]:
        assert set(entry) == keys
        assert isinstance(entry["seed"], int) and isinstance(entry["success"], bool)
        assert isinstance(entry["stages"], dict) and isinstance(entry["length"], int)
        assert entry["sparc"] is None or isinstance(entry["sparc"], float)
    assert info["per_episode"][4]["sparc"] is None  # nan is written as null
    assert info["per_episode"][1]["latency_median_ms"] == pytest.approx(20.0)
    assert set(info["aggregated"]) == {
        "confidence", "tasks", "average", "latency", "peak_memory", "parameters", "sparc",
    }  # fmt: skip
    assert info["aggregated"]["tasks"]["count"]["stages"]["scoops_exact"]["count"] == 2
    # a write that fails leaves the previous file intact and no temp file behind
    before = path.read_text()
    with pytest.raises(TypeError):
        write_eval_info(path, results, {"bad": object()})
    assert path.read_text() == before and os.listdir(tmp_path) == ["eval_info.json"]


def test_tables_plot_and_video(tmp_path):
    recat = aggregate(_results())
    memoryless = aggregate([r for r in _results() if r.task == "count"])
    table = markdown_table({"ReCAT": recat, "no memory": memoryless})
    lines = table.splitlines()
    header = lines[0]
    for label in [
        "0 scoops",
        "1 scoop",
        "2 scoops",
        "3 or more",
        "flower planted",
        "pot on stove",
        "≈3 s wait",
    ]:
        assert label in header
    assert header.endswith("| Avg. |")
    assert lines[2].startswith("| ReCAT | 0 | 25 | 50 | 25 |") and lines[2].endswith("| 50 |")
    assert lines[3].startswith("| no memory |") and lines[3].count("--") == 6  # no timer
    summary = summary_table({"ReCAT": recat})
    assert "50% [15, 85]" in summary and "SPARC" in summary
    with pytest.raises(ValueError, match="aggregated_by_method"):
        markdown_table({})

    png = plot_stages({"ReCAT": recat, "no memory": memoryless}, tmp_path / "stages.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1000

    frames = np.random.default_rng(0).integers(0, 255, (6, 15, 17, 3), dtype=np.uint8)
    mp4 = write_video(frames, tmp_path / "videos" / "clip.mp4", fps=15)
    assert mp4.stat().st_size > 0
    with imageio.get_reader(mp4) as reader:
        decoded = [f for f in reader]
    assert len(decoded) == 6 and decoded[0].shape == (16, 18, 3)  # padded to even sizes
    with pytest.raises(ValueError, match="frames"):
        write_video(frames[..., 0], tmp_path / "bad.mp4", fps=15)


def test_evaluate_writes_every_artefact(tmp_path):
    agg = evaluate(
        ExpertPolicy(),
        ["pick_place"],
        episodes=2,
        num_envs=1,
        seed=0,
        out_dir=tmp_path,
        videos=1,
        name="expert",
        env_options={"image_size": 16},
    )
    assert agg["tasks"]["pick_place"]["successes"] == 2
    assert sorted(os.listdir(tmp_path)) == ["eval.md", "eval_info.json", "stages.png", "videos"]
    assert os.listdir(tmp_path / "videos") == ["pick_place_episode000.mp4"]
    assert (tmp_path / "videos" / "pick_place_episode000.mp4").stat().st_size > 0
    info = json.loads((tmp_path / "eval_info.json").read_text())
    assert [e["video"] for e in info["per_episode"]] == ["videos/pick_place_episode000.mp4", None]
    assert info["aggregated"]["parameters"] == {"total": 0, "trainable": 0}
    text = (tmp_path / "eval.md").read_text()
    assert "| expert | 100 | 100 | 100 |" in text and "cube grasped" in text
