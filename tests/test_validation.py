"""Refusals that change nothing, options checked where they are parsed, one error style for
every command (issue 19, items 5-7 and the unclear answers)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import pytest

from recat_rl.cli import main
from recat_rl.data.collect import CollectConfig, collect
from recat_rl.modules.configuration import PolicyConfig
from recat_rl.nn import build_mixer

FAST = ["--policy.preset", "tiny", "--policy.cameras", "--policy.decoder.decoder-steps", "4"]
STEPS = ["--train.batch-size", "2", "--train.warmup-steps", "1", "--train.log-every", "1"]


def demos(out, task, episodes=1):
    cfg = CollectConfig(
        task=task, episodes=episodes, out=str(out), image_size=16, render_images=False,
        progress=False,
    )  # fmt: skip
    collect(cfg)
    return out


@pytest.fixture(scope="module")
def pick(tmp_path_factory):
    return demos(tmp_path_factory.mktemp("pick"), "pick_place", episodes=2)


@pytest.fixture(scope="module")
def count(tmp_path_factory):
    return demos(tmp_path_factory.mktemp("count"), "count")


def train(data, run, *extra):
    return main(["train", "--data", str(data), *FAST, *STEPS, "--train.out-dir", str(run), *extra])


def snapshot(folder):
    """Every file under ``folder`` with its bytes (what a refusal must leave as it was)."""
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


# -- item 5: a refusal writes nothing ------------------------------------------------------------
def test_refused_train_leaves_the_run_as_it_was(pick, tmp_path, capsys):
    run = tmp_path / "run"
    assert train(pick, run, "--train.steps", "1") == 0
    before = snapshot(run)
    assert train(pick, run, "--train.steps", "2", "--train.lr", "0.1") == 2  # no --resume
    assert "already holds checkpoint" in capsys.readouterr().err
    assert train(pick, run, "--train.steps", "2", "--train.lr", "0.1", "--resume") == 2
    assert "lr: 0.0003 -> 0.1" in capsys.readouterr().err
    assert snapshot(run) == before  # run_config.json, train_config.json, logs: untouched


@pytest.mark.parametrize(
    "bad",
    [
        ["--image-size", "0"],
        ["--instruction", "transfer seventy scoops of sand"],
        ["--task", "maniskill:NoSuchTask-v1"],
    ],
)
def test_refused_collect_writes_nothing(tmp_path, capsys, bad):
    out = tmp_path / "demos"
    args = ["collect", "--task", "count", "--episodes", "1", "--out", str(out), "--no-progress"]
    assert main([*args, "--no-render-images", *bad]) == 2
    err = capsys.readouterr().err
    assert err.startswith("recat-rl collect: ") and err.count("\n") == 1, err
    assert not out.exists()  # not even the folder: the corrected command is not blocked
    assert main([*args, "--no-render-images", "--image-size", "16"]) == 0


# -- item 6: the dataset is part of the run -------------------------------------------------------
def test_resume_on_another_dataset_is_refused_unless_asked(pick, count, tmp_path, capsys):
    run = tmp_path / "run"
    assert train(pick, run, "--train.steps", "1") == 0
    recorded = json.loads((run / "dataset.json").read_text())
    assert [d["task"] for d in recorded] == ["pick_place"] and len(
        recorded[0]["manifest_sha256"]
    ) == 64
    assert train(count, run, "--train.steps", "2", "--resume") == 2
    err = capsys.readouterr().err
    assert "was trained on" in err and "'pick_place'" in err and "--allow-other-data" in err
    assert not (run / "checkpoints" / "step_2").exists()
    assert train(count, run, "--train.steps", "2", "--resume", "--allow-other-data") == 0
    assert [d["task"] for d in json.loads((run / "dataset.json").read_text())] == [
        "pick_place",
        "count",
    ]


# -- item 7: degenerate options -------------------------------------------------------------------
@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"d_state": 0}, "d_state: expected a positive int"),
        ({"param_budget": -5}, "param_budget: expected a positive int"),
        ({"head_dim": 0}, "head_dim: expected a positive int"),
    ],
)
def test_build_mixer_refuses_degenerate_options(options, match):
    with pytest.raises(ValueError, match=match):
        build_mixer("mamba2", 32, **options)


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"cameras": "side"}, r"got the string 'side' \(write \('side',\)\)"),
        ({"memory.d_state": 0}, "memory.d_state: expected a positive int, got 0"),
        ({"memory.num_blocks": 0}, "memory.num_blocks"),
        ({"decoder.execute": -1}, "decoder.execute"),
        ({"decoder.memory_dropout": 1.5}, "decoder.memory_dropout"),
        ({"cameras": ("side", "side")}, "distinct"),
    ],
)
def test_policy_config_refuses_degenerate_fields(fields, match):
    with pytest.raises(ValueError, match=match):
        PolicyConfig().override(fields)


def test_degenerate_cli_option_is_refused_before_the_run_exists(pick, tmp_path, capsys):
    run = tmp_path / "run"
    with pytest.raises(SystemExit) as exc:  # tyro reports the PolicyConfig check as a parse error
        train(pick, run, "--policy.memory.d-state", "0", "--train.steps", "1")
    assert exc.value.code == 2
    assert "memory.d_state: expected a positive int, got 0" in capsys.readouterr().err
    assert not run.exists()


# -- unclear answers ------------------------------------------------------------------------------
def test_finished_run_and_mismatch_messages(pick, tmp_path, capsys):
    run = tmp_path / "run"
    assert train(pick, run, "--train.steps", "1") == 0
    capsys.readouterr()
    assert train(pick, run, "--train.steps", "1", "--resume") == 0  # was a TypeError
    assert "nothing to train" in capsys.readouterr().out
    assert (
        train(pick, run, "--train.steps", "2", "--resume", "--policy.memory.num-blocks", "2") == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.endswith("in memory.num_blocks: 6 -> 2"), err  # only the field that differs


def test_divergent_run_ends_with_one_line(pick, tmp_path, capsys):
    run = tmp_path / "run"
    assert train(pick, run, "--train.steps", "4", "--train.lr", "1e30") == 1
    err = capsys.readouterr().err
    assert err.startswith("recat-rl train: step ") and "gradient norm is" in err
    assert err.count("\n") == 1


def test_bench_lists_the_checkout_scripts_from_any_directory(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["bench", "--help"]) == 0
    available = capsys.readouterr().out.strip().splitlines()[-1]
    assert available.startswith("available:") and "memory_rules" in available
    assert main(["bench", "no_such_benchmark"]) == 2
    assert "unknown benchmark 'no_such_benchmark'" in capsys.readouterr().err


def test_env_after_done_warns_and_after_close_raises():
    import recat_rl.envs  # noqa: F401  (registers the ids)

    env = gym.make("recat_rl/PickPlace-v0", image_size=16, render_images=False, max_steps=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium's checker: the observation is in its space
        env.reset(seed=0)
        action = env.unwrapped.arm.commanded
        assert env.step(action)[3]  # truncated after max_steps=1
    with pytest.warns(RuntimeWarning, match="episode has ended"):
        env.step(action)
    env.close()
    with pytest.raises(RuntimeError, match="env is closed"):
        env.unwrapped.step(action)


def test_no_pybullet_banner():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    code = "import recat_rl.envs.count"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert done.returncode == 0 and "pybullet build time" not in done.stderr + done.stdout
