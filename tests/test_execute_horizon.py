"""``benchmarks/execute_horizon.py`` rolls a study's trained policies out at several ``k``
(actions executed per chunk) on validation starts, and ``StudyConfig.execute`` sets ``k`` for
every method of a study."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest

from recat_rl.study import PROFILES, VALIDATION_SEED, StudyConfig, collect_demos, run_study
from recat_rl.training.imitation import load_policy

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import execute_horizon

TINY = dict(
    tasks=("recall",), methods=("no_memory",), demos=1, steps=2, batch_size=1, episodes=1,
    num_envs=1, max_steps=8, videos=0,
)  # fmt: skip


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    cfg = StudyConfig(out=str(tmp_path_factory.mktemp("study")), execute=2, **TINY)
    run_study(cfg)
    return cfg


def test_execute_sets_every_methods_actions_per_chunk():
    for method in ("recat", "no_memory", "short_history", "recurrent_only"):
        assert StudyConfig(execute=16).policy_config(method).decoder.execute == 16
        assert StudyConfig().policy_config(method).decoder.execute == 4  # the preset's
    with pytest.raises(ValueError, match="decoder.execute: expected at most decoder.horizon=16"):
        StudyConfig(execute=17).policy_config("recat")


def test_execute_by_task_sets_k_for_the_tasks_it_names():
    cfg = StudyConfig(execute=2, execute_by_task={"count": 16})
    assert cfg.policy_config("recat", "count").decoder.execute == 16
    assert cfg.policy_config("recat", "timer").decoder.execute == 2  # the study's k
    assert cfg.policy_config("recat").decoder.execute == 2
    quick = PROFILES["quick"]
    ks = {t: quick.policy_config("recat", t).decoder.execute for t in quick.tasks}
    assert ks == {"count": 16, "timer": 16, "recall": 4}
    with pytest.raises(ValueError, match=r"execute_by_task: unknown tasks \['cont'\]"):
        run_study(StudyConfig(out="never/made", execute_by_task={"cont": 16}))
    assert not Path("never/made").exists()


def test_the_trained_policy_executes_the_studys_k(study):
    assert load_policy(Path(study.out) / "recall" / "no_memory").queue.execute == 2


@pytest.mark.parametrize("k, samples", [(1, 8), (4, 2), (8, 1)])
def test_rollouts_replan_every_k_steps_from_the_validation_seeds(study, monkeypatch, k, samples):
    policies = []

    def loaded(path):
        policies.append(load_policy(path))
        return policies[-1]

    monkeypatch.setattr(execute_horizon, "load_policy", loaded)
    row = execute_horizon.rollouts(study, "recall", "no_memory", k, episodes=1)
    assert (row["k"], row["episodes"], row["truncated"]) == (k, 1, 1)  # 8 steps, then the limit
    assert policies[0].queue.execute == k and policies[0].queue.decoder_calls == samples
    assert row["successes"] == 0 and len(row["stages"]) == 1


def test_a_k_beyond_the_chunk_is_refused(study):
    with pytest.raises(SystemExit, match="--k: expected 1 <= k <= the chunk's horizon 16, got 17"):
        execute_horizon.rollouts(study, "recall", "no_memory", 17, episodes=1)


def test_validation_seeds_used_by_the_study_are_refused(study, tmp_path, monkeypatch):
    clash = dataclasses.replace(study, out=str(tmp_path), seed=VALIDATION_SEED, execute=None)
    collect_demos(clash, "recall")  # its demonstration starts from the validation's first seed
    monkeypatch.setitem(execute_horizon.STUDIES, "demo", clash)
    monkeypatch.setattr(sys, "argv", ["execute_horizon.py", "--episodes", "1", "--name", "x"])
    with pytest.raises(SystemExit, match=r"recall: validation seeds \[20000\] are also study"):
        execute_horizon.main()


def test_a_study_refuses_runs_trained_with_another_k(study):
    with pytest.raises(
        ValueError, match=r"\(decoder.execute: trained 2, asked 3\); give another --out"
    ):
        run_study(dataclasses.replace(study, execute=3))
    run_study(study)  # the same options: reused
