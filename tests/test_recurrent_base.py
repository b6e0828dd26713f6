"""``RecurrentModule``: a toy module that implements only ``step`` and ``sequence`` gets all of
TorchRL's recurrent-module semantics from the base, in a real TorchRL env, collector and
replay buffer (the same behaviours ``tests/test_torchrl_dropin.py`` checks for every cell)."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import set_recurrent_mode
from torchrl.modules.utils import get_primers_from_module

from recat_rl.envs.cue_recall import CueRecallEnv
from recat_rl.modules.policy import ReCATPolicy
from recat_rl.modules.recurrent import RecurrentModule, without_next_state

D, CUES = 4, 2
SUM, COUNT = ("toy", "sum"), ("toy", "count")
TOL = dict(atol=1e-5, rtol=1e-5)


class EpisodeMean(RecurrentModule):
    """``y_t``: the mean of the episode's inputs up to ``t``; state: their sum and count."""

    def __init__(self) -> None:
        super().__init__({"x": (D,)}, ["y"], {SUM: ((D,), None), COUNT: ((), torch.long)})
        self.sequence_calls = 0

    def step(self, inputs, state):
        s, n = state[SUM] + inputs["x"], state[COUNT] + 1
        return {"y": s / n.unsqueeze(-1)}, {SUM: s, COUNT: n}

    def sequence(self, inputs, state0, reset):  # parallel: cumulative sums per episode
        self.sequence_calls += 1
        x = inputs["x"]
        N, T, _ = x.shape
        pos = torch.arange(T).expand(N, T)
        start = pos * 0 if reset is None else torch.where(reset, pos, 0).cummax(1).values
        first = start == 0  # still in the episode the row started in: continues state0
        total = x.cumsum(1)
        before = (total - x).gather(1, start.unsqueeze(-1).expand_as(x))
        s = total - before + first.unsqueeze(-1) * state0[SUM].unsqueeze(1)
        n = torch.where(first, state0[COUNT].view(N, 1) + pos + 1, pos - start + 1)
        return {"y": s / n.unsqueeze(-1)}, {SUM: s[:, -1], COUNT: n[:, -1]}


class SteppedMean(EpisodeMean):
    """The same module with the base's default ``sequence`` (one ``step`` per time step)."""

    sequence = RecurrentModule.sequence


MODULES = {"parallel": EpisodeMean, "stepped": SteppedMean}


def agent(module):
    torch.manual_seed(0)
    embed = TensorDictModule(torch.nn.Linear(CUES + 1, D), ["observation"], ["x"])
    logits = TensorDictModule(torch.nn.Linear(D, CUES), ["y"], ["logits"])
    pick = TensorDictModule(
        lambda lg: torch.nn.functional.one_hot(lg.argmax(-1), CUES), ["logits"], ["action"]
    )
    return TensorDictSequential(embed, module, logits, pick)


def make_env(policy, n: int = 3):
    factories = [functools.partial(CueRecallEnv, CUES, 2, 5, seed=i) for i in range(n)]
    primer = get_primers_from_module(policy)  # TorchRL finds the base's primer
    return TransformedEnv(SerialEnv(n, factories), Compose(InitTracker(), primer))


def collect(policy, batches: int = 2, steps: int = 10) -> list[TensorDict]:
    env = make_env(policy)
    check_env_specs(env)
    collector = Collector(env, policy, frames_per_batch=3 * steps, total_frames=-1)
    out = []
    for batch in collector:
        out.append(batch.clone())
        if len(out) == batches:
            break
    collector.shutdown()
    return out


def replay(policy, batch: TensorDict) -> TensorDict:
    inputs = batch.exclude("x", "y", "logits", "action", "next").clone()
    with set_recurrent_mode(True), torch.no_grad():
        return policy(inputs)


def piece_ends(is_init: torch.Tensor) -> torch.Tensor:
    is_init = is_init.squeeze(-1)
    return torch.cat([is_init[:, 1:], torch.ones_like(is_init[:, :1])], dim=-1)


@pytest.mark.parametrize("kind", list(MODULES))
def test_collector_batches_replay_in_recurrent_mode_with_exact_piece_end_states(kind):
    module = MODULES[kind]()
    policy = agent(module)
    batches = collect(policy)
    assert not batches[1]["is_init"][:, 0].all()  # the second batch starts mid-episode
    for batch in batches:
        is_init = batch["is_init"].squeeze(-1)
        assert is_init[:, 1:].any() and not (is_init == is_init[:1]).all()  # staggered resets
        out = replay(policy, batch)
        torch.testing.assert_close(out["y"], batch["y"], **TOL)
        torch.testing.assert_close(out["logits"], batch["logits"], **TOL)
        ends = piece_ends(batch["is_init"])
        for k in module.state_keys():
            got = out[("next", *k)]
            torch.testing.assert_close(got[ends], batch[("next", *k)][ends], **TOL)
            assert not got[~ends].any()
    # the count the collector stored is the episode step: state carried across batches
    steps = batches[1][COUNT][:, 0]
    assert (steps[~batches[1]["is_init"][:, 0, 0]] > 0).all()


@pytest.mark.parametrize("kind", list(MODULES))
def test_slice_sampler_sample_flat_and_batched(kind):
    module = MODULES[kind]()
    policy = agent(module)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(1000),
        sampler=SliceSampler(slice_len=4, traj_key=("collector", "traj_ids"), strict_length=True),
        batch_size=4 * 8,
    )
    for batch in collect(policy):
        rb.extend(batch.reshape(-1))
    flat = rb.sample()  # [B*T]: one row in recurrent mode, an is_init at every slice start
    assert not rb[:]["is_init"][flat["index"].view(8, 4)[:, 0]].all()  # some start mid-episode
    out_flat = replay(policy, flat)
    batched = flat.reshape(8, 4)
    batched.names = [None, "time"]
    out = replay(policy, batched)
    torch.testing.assert_close(out_flat["y"], flat["y"], **TOL)
    torch.testing.assert_close(out["y"].reshape(-1, D), flat["y"], **TOL)
    assert not batched["is_init"][:, 1:].any()  # one piece per row: one sequence call
    for k in module.state_keys():  # exact at each row's last step, zero elsewhere
        want = batched[("next", *k)][:, -1]
        torch.testing.assert_close(out[("next", *k)][:, -1], want, **TOL)
        assert not out[("next", *k)][:, :-1].any()
    with without_next_state(policy):  # carried states at the inner slice starts: still pieces
        torch.testing.assert_close(replay(policy, flat)["y"], flat["y"], **TOL)


def sequence_td(B: int, T: int, resets: dict[int, list[int]]) -> TensorDict:
    td = TensorDict(
        {"x": torch.randn(B, T, D), "is_init": torch.zeros(B, T, 1, dtype=torch.bool)}, [B, T]
    )
    td["is_init"][:, 0] = True
    for row, ts in resets.items():
        td["is_init"][row, ts] = True
    return td


def by_hand(seq: TensorDict) -> torch.Tensor:
    """The episode means of ``seq`` computed directly."""
    y = torch.empty_like(seq["x"])
    for b in range(seq.shape[0]):
        for t in range(seq.shape[1]):
            s = t
            while not seq["is_init"][b, s] and s:
                s -= 1
            y[b, t] = seq["x"][b, s : t + 1].mean(0)
    return y


@pytest.mark.parametrize("kind", list(MODULES))
def test_modes_missing_state_and_next_state_off(kind):
    module = MODULES[kind]()
    seq = sequence_td(3, 7, {0: [3], 1: [2, 3, 6]})
    expected = by_hand(seq)
    with set_recurrent_mode(True):
        out = module(seq.clone())  # no state stored: zeros, as TorchRL's modules
    torch.testing.assert_close(out["y"], expected, **TOL)
    # pieces of one length run as one sequence call (lengths 3, 4 | 2, 1, 3, 1 | 7: five)
    module.sequence_calls = 0
    with set_recurrent_mode(True):
        module(seq.clone())
    assert module.sequence_calls == (5 if kind == "parallel" else 0)
    with without_next_state(module), set_recurrent_mode(True):  # one call with resets
        module.sequence_calls = 0
        off = module(seq.clone())
        assert module.sequence_calls == (1 if kind == "parallel" else 0)
    torch.testing.assert_close(off["y"], expected, **TOL)
    assert ("next", *SUM) not in off.keys(True) and module.next_state
    # sequential mode: every leading dim is batch (also a "time" dim, unless strict)
    seq.names = [None, "time"]
    steps = module(seq.clone())
    torch.testing.assert_close(steps["y"], seq["x"])  # every entry is its own first step
    module.strict = True
    with pytest.raises(ValueError, match="outside recurrent mode.*strict=True"):
        module(seq.clone())


@pytest.mark.parametrize("kind", list(MODULES))
def test_stored_state_continues_and_is_init_zeroes_it(kind):
    module = MODULES[kind]()
    td = TensorDict(
        {
            "x": torch.ones(2, D),
            "is_init": torch.tensor([[True], [False]]),
            SUM: torch.full((2, D), 3.0),
            COUNT: torch.tensor([1, 1]),
        },
        [2],
    )
    out = module(td)
    assert out["y"][:, 0].tolist() == [1.0, 2.0]  # row 0 starts an episode: its state is zero
    assert out[("next", *COUNT)].tolist() == [1, 2]
    assert td[COUNT].tolist() == [1, 1]  # the stored state is not written in place


def test_bad_input_names_what_was_wrong():
    module = EpisodeMean()
    td = TensorDict({"x": torch.randn(2, D), "is_init": torch.zeros(2, 1, dtype=torch.bool)}, [2])
    module(td.clone())  # a missing state reads as zeros ...
    module.strict = True  # ... unless strict, on a row that does not start an episode
    with pytest.raises(KeyError, match=r"\('toy', 'sum'\).*strict=True.*make_tensordict_primer"):
        module(td.clone())
    with pytest.raises(ValueError, match=r"\('toy', 'sum'\): expected state shape \[2, 4\]"):
        module(td.clone().set(SUM, torch.zeros(2, 3)).set(COUNT, torch.zeros(2).long()))
    with pytest.raises(KeyError, match="is_init.*InitTracker"):
        module(td.exclude("is_init"))
    with pytest.raises(KeyError, match=r"'x': missing input of shape \[\*B, 4\]"):
        module(td.exclude("x"))
    with pytest.raises(ValueError, match=r"'x': expected shape \[2, 4\], got \[2, 5\]"):
        module(td.clone().set("x", torch.randn(2, 5)))
    with set_recurrent_mode(True), pytest.raises(ValueError, match="needs a time dim"):
        module(td[0])
    with pytest.raises(ValueError, match="inputs: expected at least one"):
        RecurrentModule({}, ["y"], {SUM: ((D,), None)})


def test_primer_and_keys():
    module = EpisodeMean()
    assert module.in_keys == ["x", "is_init", SUM, COUNT]
    assert module.out_keys == ["y", ("next", *SUM), ("next", *COUNT)]
    primer = get_primers_from_module(TensorDictSequential(module))
    zero = primer.primers.zero()
    assert zero[SUM].shape == (D,) and zero[COUNT].dtype == torch.long
    assert module.state_keys(include_next=True) == [SUM, COUNT, ("next", *SUM), ("next", *COUNT)]


def test_policy_primers_are_collected_once_with_torchrl():
    policy = ReCATPolicy.from_preset("tiny", action_dim=2, cameras=("side",), state_dim=3)
    state = [*policy.memory.state_keys(), *policy.queue.state_keys()]

    def primed(compose) -> list:
        return [k for t in compose for k in t.primers.keys(True, True)]

    assert primed(policy.make_tensordict_primer()) == state  # memory, then the queue
    assert primed(get_primers_from_module(policy)) == state  # the policy's, not twice


def test_without_next_state_reaches_the_networks_of_a_torchrl_loss():
    """``ClipPPOLoss`` keeps actor and critic outside its submodules; the block must still
    switch their shared cell off (else PPO pays for ``("next", state)`` grids it never reads)."""
    from torchrl.modules import OneHotCategorical, ProbabilisticActor, ValueOperator
    from torchrl.objectives import ClipPPOLoss

    cell = EpisodeMean()
    head = TensorDictModule(torch.nn.Linear(D, CUES), ["y"], ["logits"])
    actor = ProbabilisticActor(
        TensorDictSequential(cell, head), ["logits"], distribution_class=OneHotCategorical
    )
    critic = TensorDictSequential(cell, ValueOperator(torch.nn.Linear(D, 1), in_keys=["y"]))
    loss_fn = ClipPPOLoss(actor, critic)
    assert "actor_network" not in dict(loss_fn.named_children())  # why the search is needed
    with without_next_state(loss_fn):
        assert not cell.next_state
    assert cell.next_state
