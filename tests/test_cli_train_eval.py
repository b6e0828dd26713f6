"""The ``recat-rl`` cycle on a tiny config: collect -> train -> checkpoint -> resume -> eval,
and the command's answers to bad input."""

from __future__ import annotations

import json

import pytest

from recat_rl.cli import main

TINY = ["--policy.preset", "tiny", "--policy.encoder.image-size", "32", "--train.batch-size", "2"]
TRAIN = ["--train.warmup-steps", "1", "--train.log-every", "1", "--train.checkpoint-every", "1"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    assert (
        main(
            [
                "collect",
                "--task",
                "count",
                "--episodes",
                "2",
                "--out",
                str(out),
                "--image-size",
                "32",
                "--no-progress",
            ]
        )
        == 0
    )
    return out


def test_train_resume_eval_cycle(demos, tmp_path):
    run = tmp_path / "run"
    args = ["train", "--data", str(demos), *TINY, *TRAIN, "--train.out-dir", str(run)]
    assert main([*args, "--train.steps", "2"]) == 0
    assert (run / "checkpoints" / "step_2" / "model.safetensors").exists()
    saved = json.loads((run / "run_config.json").read_text())["policy"]
    assert saved["preset"] == "tiny"  # and the dataset's dimensions and cameras, resolved:
    assert (saved["action_dim"], saved["state_dim"], saved["cameras"]) == (8, 8, ["side", "wrist"])
    assert main([*args, "--train.steps", "3", "--resume"]) == 0  # continues from step 2
    assert (run / "checkpoints" / "step_3").exists()
    out = tmp_path / "eval"
    assert (
        main(
            [
                "eval",
                "--checkpoint",
                str(run),
                "--episodes",
                "1",
                "--num-envs",
                "1",
                "--max-steps",
                "10",
                "--videos",
                "1",
                "--image-size",
                "32",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert len(info["per_episode"]) == 1 and "count" in info["aggregated"]["tasks"]
    assert (out / "stages.png").stat().st_size > 0 and list((out / "videos").glob("*.mp4"))


def test_bad_input_exits_non_zero_and_overwrites_nothing(demos, tmp_path, capsys):
    assert main(["eval", "--checkpoint", str(tmp_path / "missing")]) == 2
    assert "missing" in capsys.readouterr().err
    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--data",
                str(demos),
                *TINY,
                "--policy.action-dim",
                "3",
                "--train.out-dir",
                str(run),
            ]
        )
        == 2
    )
    assert "action_dim=3" in capsys.readouterr().err and not (run / "checkpoints").exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", "--data", str(empty), *TINY, "--train.out-dir", str(run)]) == 2
    assert "no finished episodes" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # a key that does not exist: tyro suggests the closest
        main(["train", "--train.step", "3"])
    assert exc.value.code != 0
    assert "--train.steps" in capsys.readouterr().err
    assert main(["frobnicate"]) == 2
    assert "unknown command 'frobnicate'" in capsys.readouterr().err


def test_policy_config_takes_what_the_dataset_has_and_refuses_what_it_lacks(demos):
    from recat_rl.modules.configuration import PolicyConfig
    from recat_rl.training.data import EpisodeBatches

    data = EpisodeBatches(demos, batch_size=1)
    resolved = PolicyConfig(preset="tiny", cameras=("wrist",)).for_data(data)
    assert (resolved.action_dim, resolved.state_dim, resolved.cameras) == (8, 8, ("wrist",))
    with pytest.raises(ValueError, match=r"\['front'\] are not in the dataset"):
        PolicyConfig(cameras=("front", "side")).for_data(data)
    with pytest.raises(ValueError, match="state_dim=9"):
        PolicyConfig(state_dim=9).for_data(data)
