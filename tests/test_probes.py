"""``recat-rl probe``: rollouts of a tiny untrained checkpoint, probes held out by episode, the
results file; and a synthetic check that a probe cannot decode a count that its features lack."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import KFold, cross_val_predict
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from recat_rl.cli import main
from recat_rl.envs.count import SHORT_INSTRUCTION, CountEnv
from recat_rl.evaluation.probes import fit_probe

ENV = ["--image-size", "32", "--control-hz", "5", "--layout-seed", "0", "--layout-jitter", "0.03"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A checkpoint after one training step (untrained) on 2 count demonstrations at 5 Hz."""
    root = tmp_path_factory.mktemp("probe")
    demos, run = root / "demos", root / "run"
    collect = ["collect", "--task", "count", "--episodes", "2", "--out", str(demos), *ENV]
    assert main([*collect, "--instruction", SHORT_INSTRUCTION, "--no-progress"]) == 0
    train = ["train", "--data", str(demos), "--train.out-dir", str(run), "--train.steps", "1"]
    tiny = [
        "--policy.preset",
        "tiny",
        "--policy.encoder.image-size",
        "32",
        "--train.batch-size",
        "2",
    ]
    assert main([*train, *tiny, "--train.warmup-steps", "1", "--train.log-every", "1"]) == 0
    return run


def test_probe_command_holds_out_episodes_and_writes_the_results(run, tmp_path):
    out = tmp_path / "probes.json"
    args = ["probe", "--checkpoint", str(run), "--tasks", "count", "recall", "--episodes", "4"]
    assert (
        main([*args, "--max-steps", "8", "--seed", "100", "--folds", "2", "--out", str(out)]) == 0
    )
    result = json.loads(out.read_text())
    assert {"machine", "config", "policies", "wall_s"} <= set(result)
    assert result["machine"]["threads"] == 1
    ((name, policy),) = result["policies"].items()
    assert name == "run" and list(policy["tasks"]) == ["count", "recall"]
    count, recall = policy["tasks"]["count"], policy["tasks"]["recall"]
    for task in (count, recall):
        assert task["seeds"] == [100, 101, 102, 103] and task["lengths"] == [8] * 4
    assert count["env_options"]["instruction"] == SHORT_INSTRUCTION  # the demonstrations' scenes
    assert "instruction" not in recall["env_options"]  # another task: its own instruction
    features = ["z", *(f"block{i}" for i in range(6)), "m"]
    assert list(count["features"]) == features and count["features"]["m"] == 64
    assert set(count["targets"]) == {"count", "stage"} and set(recall["targets"]) == {
        "recall",
        "stage",
    }
    # untrained and 8 steps long: no scoop yet, so the count is constant and not probed; the
    # sponge's start (the cue) differs in every episode and is
    assert count["targets"]["count"]["skipped"] and count["targets"]["count"]["steps"] == 32
    cue = recall["targets"]["recall"]
    assert cue["metric"] == "r2" and cue["steps"] == 32 and list(cue["features"]) == features
    for fold in cue["folds"]:  # split by episode: no episode on both sides
        assert fold["held_out"] and not set(fold["fitted"]) & set(fold["held_out"])
    assert sorted(e for f in cue["folds"] for e in f["held_out"]) == [0, 1, 2, 3]
    for probe in cue["features"].values():
        assert np.isfinite(probe["score"]) and len(probe["fold_scores"]) == 2
        assert len(probe["by_progress"]) == result["config"]["bins"]
    assert out.with_suffix(".png").stat().st_size > 0


def test_probe_refuses_seeds_of_the_demonstrations(run, tmp_path, capsys):
    out = tmp_path / "probes.json"
    args = ["probe", "--checkpoint", str(run), "--episodes", "2", "--max-steps", "2"]
    assert main([*args, "--seed", "0", "--out", str(out)]) == 2
    assert "overlap the demonstrations' reset seeds 0 .. 1" in capsys.readouterr().err
    assert not out.exists()


def test_probe_rollouts_cycle_the_instructions_of_the_demonstrations(run, tmp_path):
    """A dataset of several instructions (one, then two scoops): held-out rollout ``i`` gets
    the ``i % 2``-th, as in the study's evaluation, and the results record which."""
    demos, out = tmp_path / "demos", tmp_path / "probes.json"
    cycle = [CountEnv.make_instruction(n, flower=False) for n in (1, 2)]
    collect = ["collect", "--task", "count", "--episodes", "2", "--out", str(demos), *ENV]
    assert main([*collect, "--instructions", *cycle, "--no-progress"]) == 0
    args = ["probe", "--checkpoint", str(run), "--data", str(demos), "--episodes", "3"]
    assert main([*args, "--max-steps", "2", "--folds", "2", "--out", str(out)]) == 0
    count = json.loads(out.read_text())["policies"]["run"]["tasks"]["count"]
    assert count["instructions"] == [cycle[0], cycle[1], cycle[0]]
    assert "instruction" not in count["env_options"]


def test_a_run_trained_with_relative_paths_finds_its_data_from_any_directory(
    run, tmp_path, monkeypatch
):
    """A study writes ``data`` and ``out_dir`` relative to the folder it ran in; the probe
    resolves ``data`` against the run folder less ``out_dir``, not the working directory."""
    import shutil

    from recat_rl.evaluation.probe_cli import demonstrations

    study = tmp_path / "study"
    shutil.copytree(run.parent / "demos", study / "runs" / "s" / "count" / "demos")
    moved = study / "runs" / "s" / "count" / "recat"
    moved.mkdir()
    config = json.loads((run / "run_config.json").read_text())
    config["data"], config["train"]["out_dir"] = "runs/s/count/demos", "runs/s/count/recat"
    (moved / "run_config.json").write_text(json.dumps(config))
    monkeypatch.chdir(tmp_path)  # not the study's folder
    assert demonstrations(str(moved), None)["task"] == "count"


def _synthetic_count(rng: np.random.Generator, episodes: int = 24):
    """Episodes of 3 scoop cycles of random lengths, the count being the cycle index. ``z``
    holds the phase within the cycle (the same in every cycle) with noise, and a clock private to
    the episode (feature ``2 + e`` ramps from 0 to 3 over episode ``e``, 0 in the others): across
    episodes the count is not a linear function of ``z``, but within one episode the clock gives
    it away, so a probe that saw the episode's other steps decodes it."""
    zs, counts, ids = [], [], []
    for e in range(episodes):
        lengths = rng.integers(8, 15, size=3)
        clock = np.arange(lengths.sum()) / lengths.sum()
        phase = np.concatenate([2 * np.pi * np.arange(n) / n for n in lengths])
        z = np.zeros((lengths.sum(), 2 + episodes))
        z[:, :2] = np.c_[np.cos(phase), np.sin(phase)] + 0.3 * rng.standard_normal((len(z), 2))
        z[:, 2 + e] += 3 * clock
        zs.append(z)
        counts.append(np.repeat(np.arange(3), lengths))
        ids.append(np.full(lengths.sum(), e))
    return np.concatenate(zs), np.concatenate(counts), np.concatenate(ids)


def test_a_probe_held_out_by_episode_cannot_decode_a_count_that_z_lacks():
    z, count, episodes = _synthetic_count(np.random.default_rng(0))
    held_out = fit_probe(z, count, episodes, "discrete", folds=4)
    assert held_out.score < held_out.chance + 0.1  # near chance: the count is not in z
    for fitted, held in held_out.folds:
        assert not set(fitted) & set(held)
    # the check could fail: the same probe split by step (episodes on both sides) decodes it
    probe = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000))
    leaky = cross_val_predict(probe, z, count, cv=KFold(4, shuffle=True, random_state=0))
    assert (leaky == count).mean() > 0.9
    # and a feature that holds the count (a memory) is decoded on the same held-out episodes
    memory = np.c_[
        z, np.eye(3)[count] + 0.1 * np.random.default_rng(1).standard_normal((len(z), 3))
    ]
    assert fit_probe(memory, count, episodes, "discrete", folds=4).score > 0.95
