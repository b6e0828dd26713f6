"""ManiSkill3 integration: the TorchRL env of registered tasks (PickCube and ReCAT's memory
tasks), rollouts with ReCAT in a Collector, ParallelEnv on CPU, experts, demonstrations, and
the task names the collect/eval pipeline accepts.

Needs the ``maniskill`` extra and a Vulkan device (lavapipe on CPU; ``scripts/install_lavapipe.sh``).
"""

from __future__ import annotations

import json

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from recat_rl import keys
from recat_rl.cli import main
from recat_rl.data.collect import CollectConfig, ExpertPolicy, collect
from recat_rl.envs import base_task, make_env, make_expert
from recat_rl.envs.maniskill.env import ManiSkillEnv
from recat_rl.envs.maniskill.experts import ManiSkillExpert
from recat_rl.envs.maniskill.tasks import TASKS
from recat_rl.evaluation.rollout import run_episodes
from recat_rl.modules import ReCATPolicy
from recat_rl.training.data import MASK, EpisodeBatches

SIZE = 32  # the tiny preset's image size
RGB_CAMERAS = {"PickCube-v1": ("base_camera",), **{t: ("side", "wrist") for t in TASKS}}
TASK_IDS = ["PickCube-v1", *TASKS]


def recat_policy(env, cameras) -> ReCATPolicy:
    spec = env.full_action_spec["action"]
    state_dim = env.observation_spec[keys.STATE].shape[-1]
    policy = ReCATPolicy.from_preset(
        "tiny", action_dim=spec.shape[-1], cameras=cameras, state_dim=state_dim
    ).eval()
    # actions normalized to the controller's box: centre and a quarter of its width
    policy.set_normalization(
        {"mean": (spec.low + spec.high) / 2, "std": (spec.high - spec.low) / 4}
    )
    return policy


@pytest.fixture(scope="module")
def renderer():
    """One rendering env kept open for the module: SAPIEN's render system (and its compiled
    shaders) lives while an env holds it, so later rgb envs start in under a second."""
    env = ManiSkillEnv("PickCube-v1", obs_mode="rgb", image_size=SIZE)
    yield env
    env.close()


@pytest.mark.parametrize("env_id", TASK_IDS)
def test_rgb_rollout_with_the_recat_policy_in_a_collector(env_id, renderer):
    env = make_env(f"maniskill:{env_id}", obs_mode="rgb", image_size=SIZE, max_steps=4)
    check_env_specs(env)
    cameras = RGB_CAMERAS[env_id]
    policy = recat_policy(env, cameras)
    env.append_transform(policy.make_tensordict_primer())
    collector = Collector(env, policy, frames_per_batch=6, total_frames=6)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == (6,)
    for cam in cameras:
        img = batch["next"][keys.image(cam)]
        assert img.dtype == torch.uint8 and img.shape == (6, 3, SIZE, SIZE)
        assert img.float().std() > 0  # rendered, not blank
    # the time limit (4 steps) truncates, the next episode starts with is_init
    assert batch["next", "truncated"][3].item() and batch["is_init"][4].item()
    assert torch.isfinite(batch["action"]).all()
    assert set(base_task(env).stage_fields) <= set(batch["next"].keys())
    env.close()


@pytest.mark.parametrize("env_id", TASK_IDS)
def test_state_rollout_with_the_recat_policy_in_a_collector(env_id):
    env = make_env(f"maniskill:{env_id}", obs_mode="state", max_steps=5)
    check_env_specs(env)
    policy = recat_policy(env, cameras=())  # instruction and proprioception only
    env.append_transform(policy.make_tensordict_primer())
    collector = Collector(env, policy, frames_per_batch=10, total_frames=10)
    batch = next(iter(collector))
    collector.shutdown()
    assert ("observation", "image") not in batch.keys(True)
    state = batch[keys.STATE]
    assert state.shape[0] == 10 and torch.isfinite(state).all()
    # the arm moves: joint positions (first entries of the state) change within an episode
    assert (state[4, :7] - state[0, :7]).abs().max() > 1e-4
    assert batch["next", "done"].reshape(-1).tolist() == [False] * 4 + [True] + [False] * 4 + [True]
    assert torch.isfinite(batch["action"]).all() and batch[keys.M].shape == (10, 64)
    env.close()


def test_parallel_env_on_cpu_batches_processes_and_seeds_reproduce():
    env = make_env("maniskill:PickCube-v1", num_envs=2, obs_mode="state", max_steps=3)
    check_env_specs(env)
    first = env.reset(list_of_kwargs=[{"seed": 1}, {"seed": 2}])
    again = env.reset(list_of_kwargs=[{"seed": 2}, {"seed": 2}])
    rollout = env.rollout(3, break_when_any_done=False)
    env.close()
    assert first.batch_size == (2,) and rollout.batch_size == (2, 3)
    state = first[keys.STATE]
    assert not torch.equal(state[0], state[1])  # different seeds, different cube
    torch.testing.assert_close(again[keys.STATE][1], state[1])  # same seed, same start
    torch.testing.assert_close(again[keys.STATE][0], state[1])
    assert rollout["next", "truncated"][:, -1].all()


@pytest.mark.parametrize("env_id", list(TASKS))
def test_expert_succeeds_and_the_stage_fields_record_the_episode(env_id):
    env = make_env(f"maniskill:{env_id}", obs_mode="state")
    task = base_task(env)
    for seed in (0, 1):
        env.set_seed(seed)
        td = env.reset()
        policy = ExpertPolicy(make_expert(task, seed=seed))
        out = env.rollout(task.max_steps, policy, tensordict=td, auto_reset=False)
        last = out["next"][-1]
        assert last["success"].item() and last["terminated"].item(), (env_id, seed)
        assert out["next", "reward"][-1].item() == 1.0
        assert not out["next", "success"][:-1].any()
        if env_id == "RecatCount-v1":
            scoops = out["next", "scoops"].squeeze(-1)
            assert scoops[-1].item() == last["count_target"].item() == 2
            assert (scoops.diff() >= 0).all() and scoops[0] == 0
        elif env_id == "RecatTimer-v1":
            assert last["wait_ok"].item() and abs(last["wait_s"].item() - 3.0) <= 0.3
        else:
            assert out["next", "on_plate"].squeeze(-1).float().argmax() > 0
            assert 0 <= last["return_error"].item() <= 0.03
    env.close()


def test_a_wrong_count_fails_and_terminates():
    """An expert planned for 3 scoops on a 2-scoop instruction over-scoops: a failure."""
    env = ManiSkillEnv("RecatCount-v1", instruction="scoop soil into the pot two times")
    wrong = ManiSkillEnv("RecatCount-v1", instruction="scoop soil into the pot three times")
    td = env.reset(seed=3)
    wrong.reset(seed=3)  # same layout (same seed): the expert's plan for N = 3 drives env
    expert = ManiSkillExpert(env.unwrapped, make_expert(wrong, seed=0).plan)
    for _ in range(env.max_steps):
        td = env.step(td.set("action", torch.from_numpy(expert.act())))["next"]
        if td["done"].item():
            break
    assert td["terminated"].item() and not td["success"].item()
    assert td["finished"].item() and td["scoops"].item() == 3 and td["reward"].item() == -1.0
    env.close()
    wrong.close()


def test_demonstrations_collect_into_the_dataset_layout(tmp_path):
    config = CollectConfig(
        task="maniskill:RecatTimer-v1",
        episodes=2,
        out=str(tmp_path),
        progress=False,
        render_images=False,
        instruction="touch the stove, wait two seconds, then touch the pepper",
    )
    assert collect(config) == [0, 1]
    batches = EpisodeBatches(tmp_path, batch_size=2)
    assert len(batches) == 2 and batches.action_dim == 4
    batch = batches(0, torch.Generator().manual_seed(0))
    assert batch[keys.STATE].shape[:2] == batch[MASK].shape
    assert batch[keys.INSTRUCTION][0][0].startswith("touch the stove, wait two")
    assert batch["wait_ok"][batch[MASK]].any()
    # recat-rl train takes the dataset as it takes a PyBullet one: dimensions and cameras from it
    run = tmp_path / "run"
    args = ["train", "--data", str(tmp_path), "--policy.preset", "tiny", "--train.steps", "1"]
    args += ["--train.batch-size", "1", "--train.warmup-steps", "1", "--train.out-dir", str(run)]
    assert main(args) == 0
    saved = json.loads((run / "run_config.json").read_text())["policy"]
    assert (saved["action_dim"], saved["cameras"]) == (4, [])


def test_evaluation_runs_on_maniskill_task_names():
    still = TensorDictModule(lambda s: torch.zeros(*s.shape[:-1], 4), [keys.STATE], ["action"])
    results = run_episodes(
        still,
        "maniskill:RecatRecall-v1",
        episodes=2,
        num_envs=1,
        max_steps=3,
        env_options={"render_images": False},
    )
    assert [(r.seed, r.length, r.success, r.truncated) for r in results] == [
        (0, 3, False, True),
        (1, 3, False, True),
    ]
    assert set(results[0].stages) == set(TASKS["RecatRecall-v1"].stage_fields)


def test_bad_input_names_what_was_wrong():
    with pytest.raises(ValueError, match="env_id: 'NoSuchTask-v1' is not a registered"):
        make_env("maniskill:NoSuchTask-v1")
    with pytest.raises(ValueError, match="obs_mode: expected one of"):
        ManiSkillEnv("PickCube-v1", obs_mode="pointcloud")
    with pytest.raises(ValueError, match="num_envs: ManiSkill's CPU simulation holds one scene"):
        ManiSkillEnv("PickCube-v1", num_envs=2)
    with pytest.raises(ValueError, match="instruction .* 9 scoop"):
        ManiSkillEnv("RecatCount-v1", instruction="scoop nine times")
    with pytest.raises(ValueError, match="task: expected 'maniskill:<env id>'"):
        make_env("maniskill:")
