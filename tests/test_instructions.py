"""Instructions that set the quantity (issue 17, part 2): collection cycles the instructions and
records them, the expert follows each variant, evaluation reports each instruction, and
``recat-rl bench instructions`` runs end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from recat_rl.cli import main
from recat_rl.data import load_demonstrations
from recat_rl.data.collect import CollectConfig, collect
from recat_rl.data.episodes import read_episode, read_manifest
from recat_rl.envs.count import CountEnv
from recat_rl.envs.probes import expert_trajectory
from recat_rl.envs.timer import TimerEnv
from recat_rl.evaluation import ExpertPolicy, evaluate
from recat_rl.study import COUNT_TIMES, INSTRUCTION_PROFILES, PROFILES, WAIT_SECONDS

QUICK = INSTRUCTION_PROFILES["quick"]
COUNTS = QUICK.episode_instructions("count")  # one, two, three scoops; no flower
SCENE = {"control_hz": 5.0, "layout_seed": 0, "layout_jitter": 0.03}


def test_the_profiles_name_each_quantity_and_evaluate_20_rollouts_of_each():
    for cfg in INSTRUCTION_PROFILES.values():
        assert cfg.methods == ("recat", "no_memory", "short_history")
        for task, env_cls, field, values in (
            ("count", CountEnv, "count_target", COUNT_TIMES),
            ("timer", TimerEnv, "wait_target", WAIT_SECONDS),
        ):
            cycle = cfg.episode_instructions(task)
            assert "instruction" not in cfg.env_options(task)  # set per episode instead
            parsed = []
            for text in cycle:
                env = env_cls.__new__(env_cls)  # parse only: no simulator
                env.parse_instruction(text)
                parsed.append(getattr(env, field))
            assert parsed == list(values)
            assert cfg.episodes >= 20 * len(cycle)
    assert INSTRUCTION_PROFILES["full"].layout_seed is None  # fully random scenes


@pytest.mark.parametrize("profile", ["quick", "full"])
def test_every_wait_outlasts_the_short_history_window(profile):
    """A wait inside the short history's window (its frames span ``(window - 1) * stride``
    control steps) could be timed from those frames alone, without a memory."""
    cfg = INSTRUCTION_PROFILES[profile]
    memory = cfg.policy_config("short_history", "timer").memory
    span_s = (memory.history_window - 1) * memory.history_stride / cfg.control_hz
    assert 4 < span_s < min(WAIT_SECONDS)


def test_the_quick_study_takes_the_quick_tables_timer_and_recipe():
    table = PROFILES["quick"]
    for text in QUICK.episode_instructions("timer"):
        env = TimerEnv.__new__(TimerEnv)
        env.parse_instruction(text)
        assert env.take_off and env.start_held  # the pot gripped, taken off after the wait
    for task in ("count", "timer"):
        assert QUICK.task_steps(task) == table.task_steps(task)
        assert QUICK.policy_config("recat", task) == table.policy_config("recat", task)


@pytest.mark.parametrize("profile", ["quick", "full"])
@pytest.mark.parametrize("task", ["count", "timer"])
def test_the_expert_succeeds_on_every_instruction_of_the_profiles(profile, task):
    cfg = INSTRUCTION_PROFILES[profile]
    env_cls = CountEnv if task == "count" else TimerEnv
    options = {k: v for k, v in cfg.env_options(task).items() if k != "image_size"}
    env = env_cls(render_images=False, **options)
    try:
        for i, text in enumerate(cfg.episode_instructions(task)):
            last = expert_trajectory(env, 100 + i, options={"instruction": text}).infos[-1]
            assert last["success"], (profile, text, last)
            if task == "count":
                assert last["scoops"] == last["count_target"] == COUNT_TIMES[i]
            else:
                assert last["wait_ok"] and last["wait_target"] == WAIT_SECONDS[i]
    finally:
        env.close()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("instructions") / "demos"
    config = CollectConfig(
        task="count",
        episodes=4,
        out=str(out),
        image_size=16,
        render_images=False,
        instructions=COUNTS,
        progress=False,
        **SCENE,
    )
    collect(config)
    return config, out


def test_collection_cycles_the_instructions_and_records_each_episodes(dataset):
    _, out = dataset
    manifest = read_manifest(out)
    assert manifest["instructions"] == list(COUNTS) and "instruction" not in manifest["options"]
    assert manifest["failed_attempts"] == []  # the expert succeeded on every variant
    expected = [COUNTS[i % 3] for i in range(4)]
    assert [e["instruction"] for e in manifest["episodes"]] == expected
    for entry in manifest["episodes"]:
        td = read_episode(out, entry["index"])
        assert set(td["language_instruction"]) == {entry["instruction"]}
        assert (
            td["next", "count_target"][-1].item() == COUNT_TIMES[COUNTS.index(entry["instruction"])]
        )
        assert td["next", "success"][-1].item()
    lengths = [e["steps"] for e in manifest["episodes"][:3]]
    assert lengths == sorted(lengths) and len(set(lengths)) == 3  # more scoops, longer


def test_training_batches_carry_each_episodes_instruction(dataset):
    _, out = dataset
    by_episode = {e["index"]: e["instruction"] for e in read_manifest(out)["episodes"]}
    buffer = load_demonstrations(out, episodes_per_batch=4)
    batch = buffer.sample()
    for b in range(batch.shape[0]):
        episode = int(batch["episode"][b, 0])
        texts = batch["language_instruction"][b]
        assert texts[0] == by_episode[episode]
        mask = batch["collector", "mask"][b]
        assert {t for t, real in zip(texts, mask.tolist(), strict=True) if real} == {
            by_episode[episode]
        }


def test_a_rerun_with_other_instructions_is_refused(dataset):
    config, _ = dataset
    with pytest.raises(ValueError, match="holds a dataset of"):
        collect(CollectConfig(**{**vars(config), "instructions": COUNTS[:2]}))
    with pytest.raises(ValueError, match="holds a dataset of"):
        collect(CollectConfig(**{**vars(config), "instructions": ()}))
    assert collect(config) == [0, 1, 2, 3]  # the same command resumes (nothing to add)


def test_bad_instructions_are_refused_before_anything_is_written(tmp_path):
    base = dict(task="count", episodes=1, image_size=16, render_images=False, progress=False)
    with pytest.raises(ValueError, match="scoop once"):
        collect(CollectConfig(**base, out=str(tmp_path / "a"), instructions=("scoop once",)))
    with pytest.raises(ValueError, match="together with instructions"):
        collect(
            CollectConfig(
                **base, out=str(tmp_path / "b"), instruction=COUNTS[0], instructions=COUNTS
            )
        )
    with pytest.raises(ValueError, match="tuple of non-empty strings"):
        collect(CollectConfig(**base, out=str(tmp_path / "c"), instructions=COUNTS[0]))
    assert not any(tmp_path.iterdir())


def test_evaluation_reports_each_instruction_and_all(tmp_path):
    agg = evaluate(
        ExpertPolicy(),
        "count",
        episodes=4,
        num_envs=1,
        seed=10_000,
        out_dir=tmp_path,
        videos=0,
        env_options={"image_size": 16, "render_images": False, **SCENE},
        instructions={"count": COUNTS},
    )
    block = agg["tasks"]["count"]
    assert list(block["instructions"]) == list(COUNTS)
    assert [r["episodes"] for r in block["instructions"].values()] == [2, 1, 1]
    for n, row in zip(COUNT_TIMES, block["instructions"].values(), strict=True):
        assert row["success_rate"] == 1.0 and row["success_ci"][1] == 1.0
        assert row["stages"]["scoops_exact"]["label"] == f"{n} scoop" + ("s" if n > 1 else "")
    assert block["episodes"] == 4 and block["stages"]["scoops_exact"]["label"] == "N scoops"
    info = json.loads((tmp_path / "eval_info.json").read_text())
    assert [e["instruction"] for e in info["per_episode"]] == [COUNTS[i % 3] for i in range(4)]
    assert [e["seed"] for e in info["per_episode"]] == [10_000 + i for i in range(4)]
    md = (tmp_path / "eval.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| ExpertPolicy |")]
    assert len(rows) == 1 + 3 + 1  # the stage table, one row per instruction, then all
    assert rows[-1].split(" | ")[1] == "all"


def test_evaluation_instructions_are_checked(tmp_path):
    with pytest.raises(ValueError, match="not evaluated"):
        evaluate(ExpertPolicy(), "count", out_dir=tmp_path, instructions={"timer": ("x",)})
    with pytest.raises(ValueError, match="together with env_options"):
        evaluate(
            ExpertPolicy(),
            "count",
            episodes=1,
            num_envs=1,
            out_dir=tmp_path,
            env_options={"instruction": COUNTS[0]},
            instructions={"count": COUNTS},
        )


def test_bench_instructions_runs_end_to_end(tmp_path, monkeypatch):
    """A tiny config of the quick profile: 3 demos and 3 rollouts (one per instruction) per
    task, 2 training steps per method; writes benchmarks/results/instructions.{json,md,png}."""
    monkeypatch.chdir(tmp_path)
    tiny = ["--demos", "3", "--episodes", "3", "--steps", "2", "--steps-by-task.count", "2"]
    tiny += ["--batch-size", "1", "--num-envs", "1", "--max-steps", "4", "--image-size", "16"]
    tiny += ["--train-workers", "1"]
    assert main(["bench", "instructions", "--quick", "--out", "run", *tiny]) == 0
    result = json.loads(Path("benchmarks/results/instructions.json").read_text())
    assert result["profile"] == "quick"
    assert {"code", "cpu_count", "torch"} <= set(result["machine"])
    assert set(result["success_by_instruction"]) == {"recat", "no_memory", "short_history"}
    for method, tasks in result["success_by_instruction"].items():
        assert list(tasks) == ["count", "timer"]
        assert list(tasks["count"]) == list(COUNTS)
        assert list(tasks["timer"]) == list(QUICK.episode_instructions("timer"))
        for task in tasks:
            block = result["aggregated"][method]["tasks"][task]
            assert [r["episodes"] for r in block["instructions"].values()] == [1, 1, 1]
    for task in ("count", "timer"):
        seeds = result["seeds"][task]
        assert len(seeds["demonstration"]) == 3 and len(seeds["evaluation"]) == 3
        assert not set(seeds["demonstration"]) & set(seeds["evaluation"])
        manifest = read_manifest(Path("run") / task / "demos")
        assert [e["instruction"] for e in manifest["episodes"]] == list(
            QUICK.episode_instructions(task)
        )
    md = Path("benchmarks/results/instructions.md").read_text()
    assert "## Per instruction" in md
    assert "](instructions.png)" in md and Path("benchmarks/results/instructions.png").is_file()
    for method in ("recat", "no_memory", "short_history"):
        assert sum(line.startswith(f"| {method} | ") for line in md.splitlines()) >= 1 + 2 * 4
