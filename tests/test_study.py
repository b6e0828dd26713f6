"""The comparative study behind ``recat-rl demo`` and ``recat-rl bench table``: shared demos,
one run per task and method, the merged tables, resumption, and bad input."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch

from recat_rl.cli import main
from recat_rl.demo import DEMO
from recat_rl.envs.count import SHORT_INSTRUCTION, CountEnv
from recat_rl.study import (
    ABLATION_PROFILES,
    COUNT_INSTRUCTION,
    EVAL_SEED,
    PROFILES,
    TIMER_INSTRUCTION,
    StudyConfig,
    run_study,
    train_runs,
)
from recat_rl.training.checkpoint import load_checkpoint


def read_json(path):
    return json.loads(Path(path).read_text())


TINY = dict(demos=1, steps=2, batch_size=1, episodes=2, num_envs=1, max_steps=6, videos=0)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    cfg = StudyConfig(out=str(out), tasks=("pick_place", "recall"), **TINY)
    return cfg, run_study(cfg)


def test_every_task_and_method_is_trained_evaluated_and_tabled(study):
    cfg, _ = study
    out = cfg.out
    for task, method in cfg.runs():
        info = read_json(f"{out}/{task}/{method}/eval/eval_info.json")
        assert info["aggregated"]["tasks"][task]["episodes"] == 2
        assert read_json(f"{out}/{task}/{method}/run_config.json")["policy"]["preset"] == "tiny"
    table = Path(f"{out}/table.md").read_text()
    assert "pick-and-place" in table.lower() or "pick_place" in table
    rows = [line for line in table.splitlines() if line.startswith("| recat |")]
    assert len(rows) == 1  # one row per method, both tasks in it
    saved = read_json(f"{out}/table.json")
    assert set(saved["success"]) == {"recat", "no_memory"}
    assert set(saved["success"]["recat"]) == {"pick_place", "recall"}
    memory = saved["aggregated"]["recat"]["parameters"]["total"]
    assert memory > saved["aggregated"]["no_memory"]["parameters"]["total"]
    assert saved["wall_time"]["total_s"] > 0


def test_one_queue_of_workers_over_all_tasks_trains_what_one_process_trains(study, tmp_path):
    cfg, _ = study
    pooled = dataclasses.replace(cfg, out=str(tmp_path), train_workers=2, threads=1)  # as here
    for task in cfg.tasks:
        shutil.copytree(f"{cfg.out}/{task}/demos", tmp_path / task / "demos")
    seconds = train_runs(pooled, cfg.runs())
    assert list(seconds) == cfg.runs()  # in the caller's order, whatever order they ran in
    for task, method in cfg.runs():
        ran = read_json(tmp_path / task / method / "run_config.json")
        assert Path(ran["data"]) == tmp_path / task / "demos"  # its own task's demonstrations
        alone = load_checkpoint(f"{cfg.out}/{task}/{method}").state_dict
        side_by_side = load_checkpoint(tmp_path / task / method).state_dict
        assert alone.keys() == side_by_side.keys()
        # the same seeds: equal up to float rounding, which this process's earlier tests can
        # change (CI's worker differed by up to 3e-6; other seeds differ by far more)
        for name, value in alone.items():
            torch.testing.assert_close(side_by_side[name], value, rtol=0, atol=1e-4)


def test_the_demos_jitter_one_nominal_scene_and_the_seeds_are_recorded(study):
    cfg, _ = study
    header = read_json(f"{cfg.out}/recall/demos/manifest.json")
    assert header["options"]["layout_seed"] == 0
    assert header["options"]["layout_jitter"] == 0.03 and header["options"]["control_hz"] == 5.0
    seeds = read_json(f"{cfg.out}/table.json")["seeds"]["recall"]
    assert seeds["evaluation"] == [EVAL_SEED, EVAL_SEED + 1]
    assert seeds["demonstration"] == [0]


@pytest.mark.parametrize("cfg", [DEMO, PROFILES["quick"]], ids=["demo", "quick"])
def test_the_cpu_studies_evaluate_20_rollouts_from_random_scenes(cfg):
    assert cfg.episodes >= 20 and cfg.layout_seed is not None and cfg.layout_jitter > 0


def test_the_demo_and_the_quick_table_count_three_scoops_and_the_ablations_two():
    """Three scoops: a memoryless guess at the decision then succeeds at most 4/27 of the time
    (two scoops: 1/4, above the demo's 20% target for the memoryless policy). The quick
    ablations keep the two scoops their recorded tables were measured on."""
    assert DEMO.env_options("count")["instruction"] == COUNT_INSTRUCTION
    assert "three scoops" in COUNT_INSTRUCTION and "flower" not in COUNT_INSTRUCTION
    env = CountEnv(COUNT_INSTRUCTION, render_images=False)
    assert env.count_target == 3
    env.close()
    cfg = PROFILES["quick"]
    assert cfg.env_options("count")["instruction"] == COUNT_INSTRUCTION
    assert cfg.task_steps("count") == DEMO.steps
    ablations = ABLATION_PROFILES["quick"]
    assert ablations.env_options("count")["instruction"] == SHORT_INSTRUCTION
    assert ablations.task_steps("count") == 3000
    timer = cfg.env_options("timer")["instruction"]
    assert timer == TIMER_INSTRUCTION and "eight seconds" in timer and "off the stove" in timer
    assert "the pot in the gripper" in timer
    assert cfg.env_options("recall")["cue_slots"] == 3


def test_the_full_study_keeps_the_papers_random_scenes():
    full = PROFILES["full"]
    assert full.layout_seed is None and "cue_slots" not in full.env_options("recall")
    assert "instruction" not in full.env_options("timer")  # the task's default: the pepper


def test_rerun_reuses_finished_work(study):
    cfg, result = study
    done = [Path(cfg.out, t, m) for t, m in cfg.runs()]
    stamps = {p: (p / "eval" / "eval_info.json").stat().st_mtime_ns for p in done}
    steps = {p: sorted(x.name for x in (p / "checkpoints").iterdir()) for p in done}
    again = run_study(cfg)
    assert again["success"] == result["success"]
    first, second = result["wall_time"], again["wall_time"]  # the wall time adds up
    assert first["total_s"] == pytest.approx(first["this_invocation_s"], abs=0.5)
    assert second["total_s"] == pytest.approx(
        first["total_s"] + second["this_invocation_s"], abs=0.5
    )
    for p in done:  # neither retrained nor re-evaluated
        assert (p / "eval" / "eval_info.json").stat().st_mtime_ns == stamps[p]
        assert sorted(x.name for x in (p / "checkpoints").iterdir()) == steps[p]


def test_unknown_method_fails_before_any_work(tmp_path, capsys):
    code = main(["demo", "--out", str(tmp_path / "d"), "--methods", "recat", "no_memroy"])
    assert code == 2
    assert "did you mean 'no_memory'" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_steps_by_task_sets_the_training_steps_of_the_tasks_it_names(study, tmp_path):
    cfg, _ = study
    longer = dataclasses.replace(cfg, out=str(tmp_path), steps_by_task={"recall": 4})
    for task in cfg.tasks:
        shutil.copytree(f"{cfg.out}/{task}/demos", tmp_path / task / "demos")
    train_runs(longer, cfg.runs())
    for task, method in cfg.runs():
        trained = load_checkpoint(tmp_path / task / method).trainer_state["step"]
        assert trained == (4 if task == "recall" else cfg.steps), (task, method)
    assert PROFILES["quick"].task_steps("recall") > PROFILES["quick"].task_steps("count")
    with pytest.raises(ValueError, match=r"steps_by_task: unknown tasks \['recal'\]"):
        run_study(StudyConfig(out=str(tmp_path / "never"), steps_by_task={"recal": 10}))
    with pytest.raises(ValueError, match=r"steps_by_task\['recall'\]: expected a positive int"):
        run_study(StudyConfig(out=str(tmp_path / "never"), steps_by_task={"recall": 0}))
    with pytest.raises(ValueError, match="decoder.execute: expected at most"):  # count's k
        run_study(StudyConfig(out=str(tmp_path / "never"), execute_by_task={"count": 17}))
    assert not (tmp_path / "never").exists()


def test_every_checkpoint_of_a_training_is_kept_evenly_spaced(tmp_path):
    from recat_rl.training.checkpoint import list_checkpoints

    tiny = {**TINY, "steps": 6, "episodes": 1}
    cfg = StudyConfig(out=str(tmp_path), tasks=("recall",), methods=("no_memory",), **tiny)
    run_study(dataclasses.replace(cfg, checkpoints=3))
    names = [p.name for p in list_checkpoints(tmp_path / "recall" / "no_memory")]
    assert names == ["step_2", "step_4", "step_6"]


def test_a_study_without_checkpoints_fails_before_any_work(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "d"), "--checkpoints", "0"]) == 2
    assert "checkpoints: expected a positive int, got 0" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_the_quick_ablations_are_the_demos_recipe_with_every_ablation():
    """The demo's recipe, at the quick table's (and the paper's) k = 4 actions per chunk, on the
    two-scoop task at 3,000 steps (the demo's until it moved to three scoops); the demo executes
    whole chunks (k = 16, chosen on count's validation starts)."""
    quick = ABLATION_PROFILES["quick"]
    recipe = {"out": quick.out, "methods": quick.methods, "videos": quick.videos}
    assert (DEMO.execute, quick.execute, quick.policy_config("recat").decoder.execute) == (
        16,
        None,
        4,
    )
    two_scoops = {"instructions": quick.instructions, "steps": 3000}  # the recipe they ran with
    assert dataclasses.replace(DEMO, **recipe, **two_scoops, execute=None) == quick
    assert {"recat", "recurrent_only", "attention_only", "depth2"} <= set(quick.methods)
    d_states = {quick.policy_config(m).memory.d_state for m in quick.methods}
    assert {16, 64, 128} <= d_states  # the sweep; the tiny preset's is 16
    assert {quick.policy_config(m).memory.rule for m in quick.methods} == {
        "mamba2", "mamba3", "gated_deltanet2"
    }  # fmt: skip


def test_bench_ablations_writes_its_own_results(tmp_path, monkeypatch):
    """A second seed goes to its own file (``--name``): neither the main table nor the first
    seed's ablations are touched."""
    monkeypatch.chdir(tmp_path)
    tiny = ["--demos", "1", "--steps", "2", "--batch-size", "1", "--episodes", "1"]
    tiny += ["--num-envs", "1", "--max-steps", "4", "--image-size", "16", "--train-workers", "1"]
    args = ["bench", "ablations", "--quick", "--out", "run", "--methods", "recat", "depth2"]
    assert main([*args, "--name", "ablations_seed1", "--seed", "1", *tiny]) == 0
    assert not Path("benchmarks/results/ablations.json").exists()
    result = read_json("benchmarks/results/ablations_seed1.json")
    assert result["config"]["seed"] == 1
    assert "(ablations_seed1.png)" in Path("benchmarks/results/ablations_seed1.md").read_text()
    assert result["profile"] == "quick" and result["config"]["tasks"] == ["count"]
    assert set(result["success"]) == {"recat", "depth2"}
    depth = {
        m: read_json(f"run/count/{m}/run_config.json")["policy"]["memory"]["num_blocks"]
        for m in ("recat", "depth2")
    }
    assert depth == {"recat": 6, "depth2": 2}
    assert not Path("benchmarks/results/table.json").exists()  # the main table stays as it was


@pytest.mark.parametrize("bad", [["--name"], ["--name", "--seed"], ["--name=runs/x"]])
def test_bench_refuses_a_results_name_that_is_not_a_stem(bad, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match="--name: expected a results file stem"):
        main(["bench", "ablations", "--quick", *bad])
    assert not Path("benchmarks").exists()
