"""The PPO example trains a memory cell to solve cue recall, where a memoryless actor cannot."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
from ppo_memory_cells import build_cell, train
from recat_rl.nn import count_parameters


@pytest.mark.parametrize("width", [64, 256])
def test_cells_are_built_at_matched_parameter_counts(width):
    """Within 5% of TorchRL's LSTM, the start token counted (below width 64 Mamba-2's nearest
    layouts are about 10% apart: at 32 it lands 5.0% under)."""
    budget = count_parameters(build_cell("lstm", width))
    for kind in ("gru", "mamba2", "mamba3", "gated_deltanet", "gated_deltanet2", "attention"):
        assert abs(count_parameters(build_cell(kind, width)) / budget - 1) < 0.05, kind


@pytest.mark.parametrize(
    "cell,solved,values",
    [("mamba2", True, "gae"), ("mamba2", True, "rollout"), ("mlp", False, "gae")],
)
def test_memory_solves_cue_recall_and_mlp_cannot(cell, solved, values):
    import dataclasses

    from ppo_memory_cells import PPOConfig

    result = train(
        cell, frames=4800, seed=0, config=dataclasses.replace(PPOConfig(), values=values)
    )
    if solved:
        assert result["greedy_return"] >= 0.9
    else:  # a memoryless policy cannot beat guessing (0.5) by more than sampling noise
        assert result["greedy_return"] <= 0.62
    assert result["frames"] == 5120 and result["frames_per_s"] > 0  # 8 batches of 16 x 40
    assert 0 < result["gae_s"] < result["update_s"] < result["frames"] / result["frames_per_s"]


def test_popgym_task_trains_through_the_same_loop():
    """A POPGym task through gymnasium and TorchRL's GymWrapper: two batches of 16 x 16 steps;
    every finished CountRecallEasy episode (51 steps, reward +-1/51 per step) returns in
    [-1, 1], and the cell's state reaches the env through its primer."""
    import dataclasses

    from ppo_memory_cells import POPGYM

    config = dataclasses.replace(POPGYM, steps_per_batch=64, epochs=1)
    r = train("mamba2", frames=2048, seed=0, task="CountRecallEasy", config=config)
    with pytest.raises(ValueError, match="values: expected 'gae' or 'rollout'"):
        train("mamba2", frames=2048, config=dataclasses.replace(config, values="critic"))
    assert r["frames"] == 2048 and r["episodes"] == 16 * (128 // 51)
    assert all(-1.0 - 1e-5 <= ret <= 1.0 + 1e-5 for _, ret in r["curve"])
    assert [at for at, _ in r["curve"]] == sorted(at for at, _ in r["curve"])


def test_episode_returns_sum_across_batches():
    import torch
    from tensordict import TensorDict

    from ppo_memory_cells import EpisodeReturns

    def batch(rewards, dones):
        r, d = torch.tensor(rewards, dtype=torch.float), torch.tensor(dones)
        return TensorDict({"next": {"reward": r[..., None], "done": d[..., None]}}, r.shape)

    er = EpisodeReturns(2)
    er.add(batch([[1, 1, 1], [2, 2, 2]], [[False, False, False], [False, True, False]]), 0)
    er.add(batch([[1, 1, 1], [2, 2, 2]], [[False, True, False], [False, False, False]]), 6)
    # env 1 ends at its 2nd step (frames 4), env 0 at the 2nd step of batch 2 (6 + 4)
    assert er.finished == [(4, 4.0), (10, 5.0)]
    assert er.last_fraction(0.5) == 5.0


def test_unknown_popgym_task_names_the_known_ones():
    from ppo_memory_cells import make_base_env

    with pytest.raises(ValueError, match="CountRecallEasy"):
        make_base_env("CountRecalEasy", 2, 0)


@pytest.mark.parametrize("cell", ["gru", "mamba2"])
def test_rollout_values_give_torchrls_recurrent_gae(cell):
    """``values="rollout"`` (the collector writes each step's value, the critic runs only on the
    rows' last and truncated next observations) gives the advantages and targets of TorchRL's
    GAE over the batch in recurrent mode, also across truncations (a 7-step limit) and
    terminations (cue recall's 6-10-step episodes)."""
    import dataclasses

    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector
    from torchrl.modules import set_recurrent_mode
    from torchrl.objectives.value import GAE

    from ppo_memory_cells import PPOConfig, build_agent, make_env, next_values_from_rollout
    from recat_rl.modules.recurrent import without_next_state

    torch.manual_seed(0)
    config = dataclasses.replace(PPOConfig(), num_envs=4)
    actor, critic, cell_ = build_agent(cell, torch.Size([3]), 2, config)  # cue recall: 3 -> 2
    env = make_env("cue_recall", cell_, 4, seed=0)
    policy = TensorDictSequential(actor, critic.module[-1])
    collector = Collector(env, policy, frames_per_batch=4 * 30, total_frames=4 * 30,
                          max_frames_per_traj=7)  # fmt: skip
    batch = next(iter(collector))
    collector.shutdown()
    assert batch["next", "truncated"].any() and batch["next", "terminated"].any()
    reference = batch.exclude("state_value")
    kw = dict(gamma=0.9, lmbda=0.95, average_gae=False, shifted=True)
    with without_next_state(critic), set_recurrent_mode(True), torch.no_grad():
        # room for every truncation's inserted next observation: the default budget of 1
        # marks the steps it displaces invalid
        GAE(value_network=critic, shifted_budget=30, **kw)(reference)
        next_values_from_rollout(batch, critic)
        GAE(value_network=None, **kw)(batch)
    assert reference["shifted_valid"].all()
    for key in ("advantage", "value_target"):
        torch.testing.assert_close(batch[key], reference[key], atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("cell", ["gru", "mamba2"])
def test_heads_loss_on_the_body_run_once_equals_clippposs_over_both_networks(cell):
    """``heads_loss``: the shared body run once on a minibatch, then ClipPPOLoss over the two
    heads, gives TorchRL's ClipPPOLoss(actor, critic) (the body inside each) loss and gradients,
    also on the batch without its ``("next", state)`` entries (what ``train`` minibatches), on a
    batch whose pieces start from stored states (row starts mid-episode, inner starts set)."""
    from torchrl.collectors import Collector
    from torchrl.modules import set_recurrent_mode
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from ppo_memory_cells import PPOConfig, build_agent, heads_loss, make_env, without_next_states
    from recat_rl.modules.recurrent import without_next_state

    torch.manual_seed(0)
    config = PPOConfig(num_envs=4)
    actor, critic, cell_ = build_agent(cell, torch.Size([3]), 2, config)  # cue recall: 3 -> 2
    env = make_env("cue_recall", cell_, 4, seed=0)
    collector = Collector(env, actor, frames_per_batch=4 * 30, total_frames=2 * 4 * 30)
    batch = list(collector)[-1]  # the second batch: rows start mid-episode, from stored states
    collector.shutdown()
    assert batch["is_init"][:, 1:].any()  # episodes start inside the rows
    state_keys = list(cell_.make_tensordict_primer().primers.keys(True, True))
    assert all(batch[k][:, 0].abs().sum() > 0 for k in state_keys)
    inner = batch["is_init"][:, 1:].squeeze(-1)
    for k in state_keys:  # pieces that start from a stored state, as a replay sample may hold
        batch[k][:, 1:][inner] = torch.randn_like(batch[k][:, 1:][inner])
    full = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=config.entropy_coeff)
    body, heads = heads_loss(actor, critic, config)
    params = list(dict.fromkeys([*full.parameters(), *body.parameters(), *heads.parameters()]))
    assert {id(p) for p in full.parameters()} == {id(p) for p in params}

    def loss_and_grads(run, data):
        for p in params:
            p.grad = None
        with without_next_state(body), set_recurrent_mode(True):
            out = run(data)
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            total.backward()
        return total.detach(), [p.grad.clone() for p in params]

    with without_next_state(body), set_recurrent_mode(True), torch.no_grad():
        GAE(gamma=0.99, lmbda=0.95, value_network=critic, shifted=True)(batch)
    trimmed = without_next_states(batch, cell_)  # what train() minibatches
    assert all(k in batch["next"].keys(True) for k in state_keys)
    assert not any(k in trimmed["next"].keys(True) for k in state_keys)
    assert all(k in trimmed.keys(True) for k in state_keys)  # the stored states stay
    for rows in (torch.tensor([2, 0]), torch.tensor([1, 3])):
        expected, expected_grads = loss_and_grads(full, batch[rows])
        assert all(g.abs().sum() > 0 for g in expected_grads)  # the body's parameters learn too
        for got, grads in (
            loss_and_grads(lambda td: heads(body(td)), batch[rows]),
            loss_and_grads(lambda td: heads(body(td)), trimmed[rows]),
        ):
            torch.testing.assert_close(got, expected)
            for g, e in zip(grads, expected_grads, strict=True):
                torch.testing.assert_close(g, e, atol=1e-6, rtol=1e-5)
