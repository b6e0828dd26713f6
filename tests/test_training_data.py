"""Imitation's one data path and its loss module.

* ``EpisodeBatches`` reads demonstrations through TorchRL's replay buffer (the dataset's
  ``LazyMemmapStorage`` + ``SliceSampler(output_layout="batch_time")``): a batch holds the same
  episodes, steps and mask as the hand-padded whole episodes training read before (written out
  here as the reference), and the policies' loss on it is bit-identical;
* ``ReCATLoss`` is a TorchRL ``LossModule``: one TorchRL-style step function trains it exactly as
  it trains ``ClipPPOLoss``; ``set_keys`` renames its inputs; the ``Trainer`` logs its terms.

Real parts: a dataset collected by ``recat-rl collect`` (PyBullet ``pick_place``, 16 px), TorchRL's
replay buffer, ``ClipPPOLoss``, the real ``Trainer`` with its CSV logger.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import NonTensorStack, TensorDict, pad_sequence
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss, LossModule

from recat_rl import keys
from recat_rl.data.collect import CollectConfig, collect
from recat_rl.data.dataset import dataset_stats
from recat_rl.data.episodes import read_episode, read_manifest
from recat_rl.modules.configuration import PolicyConfig
from recat_rl.training.config import TrainConfig
from recat_rl.training.data import MASK, EpisodeBatches
from recat_rl.training.loggers import read_csv
from recat_rl.training.loss import ReCATLoss
from recat_rl.training.trainer import Trainer


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect(
        CollectConfig(task="pick_place", episodes=3, out=str(out), image_size=16, progress=False)
    )
    return out


def padded_episodes(root, picks: list[int]) -> TensorDict:
    """The batch training drew before the replay buffer: the episodes ``picks`` read whole,
    zero-padded at the end to the longest, ``"mask"`` True on real steps."""
    episodes = [read_episode(root, i) for i in picks]
    texts = [ep[0].get(keys.INSTRUCTION) for ep in episodes]
    tensors = [ep.exclude(keys.INSTRUCTION, "next").to_tensordict() for ep in episodes]
    batch = pad_sequence(tensors, pad_dim=0, return_mask=True)
    batch["mask"] = batch.pop("masks").get(keys.ACTION).reshape(batch.shape)
    batch[keys.INSTRUCTION] = NonTensorStack.from_list([[t] * batch.shape[1] for t in texts])
    return batch


def policy_for(batches: EpisodeBatches, root, **changes):
    config = PolicyConfig(preset="tiny").override(
        {"encoder.image_size": 16, "decoder.decoder_steps": 8, **changes}
    )
    torch.manual_seed(0)
    policy = config.for_data(batches).build()
    policy.set_normalization(dataset_stats(root)[keys.ACTION])
    return policy


def mixed_batch(batches: EpisodeBatches, root) -> TensorDict:
    """A batch whose episodes have different lengths (so that a row is padded), without the
    dataset's longest episode (so that the buffer's padding to it is cut)."""
    longest = max(e["steps"] for e in read_manifest(root)["episodes"])
    for seed in range(50):
        batch = batches(0, torch.Generator().manual_seed(seed))
        lengths = batch.get(MASK).sum(1).tolist()
        if len(set(lengths)) > 1 and max(lengths) < longest:
            return batch
    raise AssertionError("50 batches without two episode lengths below the longest")


def test_a_batch_is_the_padded_whole_episodes_of_before(demos):
    batches = EpisodeBatches(demos, batch_size=3)
    assert (batches.action_dim, batches.state_dim, batches.cameras) == (8, 8, ("side", "wrist"))
    assert len(batches) == 3
    batch = mixed_batch(batches, demos)
    picks = batch["episode"][:, 0].tolist()
    ref = padded_episodes(demos, picks)
    mask = ref["mask"]
    assert batch.shape == ref.shape  # cut to the longest episode drawn
    assert torch.equal(batch.get(MASK), mask)
    assert (batch["episode"] == batch["episode"][:, :1]).all()  # one episode per row
    assert batch[keys.IS_INIT].squeeze(-1).sum(1).tolist() == [1] * 3  # each from its start
    for key in ref.exclude("mask", keys.INSTRUCTION).keys(True, True):
        assert torch.equal(batch.get(key)[mask], ref.get(key)[mask]), key
    assert batch[keys.INSTRUCTION] == ref[keys.INSTRUCTION]  # lists of lists of texts


@pytest.mark.parametrize("family", ["recat", "diffusion"])
def test_the_loss_on_a_batch_is_the_loss_of_before(demos, family):
    batches = EpisodeBatches(demos, batch_size=3)
    batch = mixed_batch(batches, demos)
    ref = padded_episodes(demos, batch["episode"][:, 0].tolist())
    memory = "recat" if family == "recat" else "none"
    policy = policy_for(batches, demos, **{"policy": family, "memory.kind": memory})
    loss = ReCATLoss(policy)
    torch.manual_seed(1)
    before = policy.loss(ref)
    torch.manual_seed(1)
    after = loss(batch)[loss.out_keys[0]]
    assert torch.equal(before, after)


def test_the_generator_alone_draws_the_episodes_uniformly(demos):
    batches = EpisodeBatches(demos, batch_size=2)
    draw = [batches(s, torch.Generator().manual_seed(3))["episode"][:, 0] for s in range(2)]
    assert torch.equal(*draw)  # the step index and the global stream do not enter
    g = torch.Generator().manual_seed(0)
    seen = torch.cat([batches(s, g)["episode"][:, 0] for s in range(30)])
    assert torch.bincount(seen, minlength=3).min() >= 10  # 60 draws of 3 episodes


def torchrl_step(loss_module: LossModule, td: TensorDict, optim) -> dict[str, float]:
    """One optimisation step the way TorchRL's examples train any loss module."""
    td_out = loss_module(td)
    total = sum(v for k, v in td_out.items() if k.startswith("loss_"))
    optim.zero_grad()
    total.backward()
    optim.step()
    return {k: float(v.detach()) for k, v in td_out.items() if k.startswith("loss_")}


def test_recat_loss_trains_in_a_torchrl_loop_like_clip_ppo(demos):
    actor = ProbabilisticActor(
        TensorDictModule(
            nn.Sequential(nn.Linear(3, 4), NormalParamExtractor()),
            in_keys=["observation"],
            out_keys=["loc", "scale"],
        ),
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        return_log_prob=True,
    )
    ppo = ClipPPOLoss(actor, ValueOperator(nn.Linear(3, 1), in_keys=["observation"]))
    ppo_td = TensorDict(
        {
            "observation": torch.randn(8, 3),
            "action": torch.rand(8, 2) * 1.8 - 0.9,
            "action_log_prob": torch.randn(8),
            "advantage": torch.randn(8, 1),
            "value_target": torch.randn(8, 1),
        },
        [8],
    )
    batches = EpisodeBatches(demos, batch_size=2)
    recat = ReCATLoss(policy_for(batches, demos))
    batch = batches(0, torch.Generator().manual_seed(0))
    for module, td in ((ppo, ppo_td), (recat, batch)):
        optim = torch.optim.Adam(module.parameters(), lr=1e-3)
        before = [p.detach().clone() for p in module.parameters()]
        terms = torchrl_step(module, td, optim)
        assert terms and all(torch.isfinite(torch.tensor(v)) for v in terms.values())
        moved = [not torch.equal(a, p) for a, p in zip(before, module.parameters(), strict=True)]
        assert any(moved), type(module).__name__
    assert list(terms) == recat.out_keys == ["loss_flow"]
    assert set(recat.in_keys) >= {keys.ACTION, keys.IS_INIT, MASK, keys.STATE, keys.INSTRUCTION}
    assert {p.data_ptr() for p in recat.parameters()} == {
        p.data_ptr() for p in recat.actor_network.parameters()
    }


def test_set_keys_renames_the_inputs(demos):
    batches = EpisodeBatches(demos, batch_size=2)
    batch = mixed_batch(batches, demos)
    loss = ReCATLoss(policy_for(batches, demos))
    torch.manual_seed(2)
    plain = loss(batch)["loss_flow"]
    renamed = batch.clone(False)
    renamed.rename_key_(keys.ACTION, "expert_action")
    renamed.rename_key_(MASK, "valid")
    loss.set_keys(action="expert_action", mask="valid")
    assert "expert_action" in loss.in_keys and keys.ACTION not in loss.in_keys
    torch.manual_seed(2)
    assert torch.equal(loss(renamed)["loss_flow"], plain)
    assert "expert_action" in renamed.keys() and keys.ACTION not in renamed.keys()  # untouched
    with pytest.raises(KeyError, match="expert_action"):
        loss(batch)
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(actions="a")


class TwoTerms(LossModule):
    """A loss module with two ``loss_*`` terms and a diagnostic that is not summed."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, td):
        y = self.model(td["x"])
        return TensorDict(
            {"loss_a": y.pow(2).mean(), "loss_b": 2 * y.abs().mean(), "spread": y.std().detach()}
        )


def test_the_trainer_sums_the_loss_terms_and_logs_each(tmp_path):
    model = nn.Linear(2, 1)

    def batches(step, gen):
        return TensorDict({"x": torch.randn(8, 2, generator=gen)}, [8])

    cfg = TrainConfig(
        steps=2,
        warmup_steps=1,
        log_every=1,
        checkpoint_every=2,
        out_dir=str(tmp_path),
        device="cpu",
    )
    summary = Trainer(model, TwoTerms(model), batches, cfg).fit()
    a, b, total = (read_csv(tmp_path, name) for name in ("loss_a", "loss_b", "loss"))
    assert [s for s, _ in total] == [1, 2]
    for (_, va), (_, vb), (_, vt) in zip(a, b, total, strict=True):
        assert vt == pytest.approx(va + vb, rel=1e-6)
    assert summary["loss"] == pytest.approx(summary["loss_a"] + summary["loss_b"], rel=1e-6)
    assert "spread" not in summary
