"""Memory cells as TorchRL recurrent modules: rollouts in real batched envs and collectors,
replayed in recurrent mode from collector batches and from a SliceSampler replay buffer."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import Compose, InitTracker, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import set_recurrent_mode

from recat_rl.envs.cue_recall import CueRecallEnv
from recat_rl.modules import MemoryCell, RecurrentMemory, make_memory_cell
from recat_rl.modules.memory_cell import MemoryCell as _MemoryCell
from recat_rl.modules.recurrent import without_next_state

D, CUES = 16, 3
SMALL = {
    "lstm": {},
    "gru": {},
    "mamba2": dict(d_state=8, head_dim=8),
    "mamba3": dict(d_state=8, head_dim=8),
    "gated_deltanet": dict(num_heads=2),
    "gated_deltanet2": dict(num_heads=2),
    "attention": dict(num_heads=2, max_context=16),  # smaller than a batch row: the window slides
}
OUTPUTS = ["features", "logits", "action"]


def actor(cell) -> TensorDictSequential:
    """The same actor network around any memory cell."""
    embed = TensorDictModule(torch.nn.Linear(CUES + 1, D), ["observation"], ["embed"])
    head = TensorDictModule(torch.nn.Linear(D, CUES), ["features"], ["logits"])
    pick = TensorDictModule(
        lambda logits: torch.nn.functional.one_hot(logits.argmax(-1), CUES), ["logits"], ["action"]
    )
    return TensorDictSequential(embed, cell, head, pick)


def cell_of(kind: str):
    cell = make_memory_cell(
        kind, D, in_key="embed", out_key="features", state_key_prefix=("mem",), **SMALL[kind]
    )
    if isinstance(cell, MemoryCell):  # a trained start token: replays must place it alike
        torch.nn.init.normal_(cell.start_token)
    return cell


def make_env(cell, n: int = 3, parallel: bool = False, length=(4, 9)):
    base = (ParallelEnv if parallel else SerialEnv)(
        n, [functools.partial(CueRecallEnv, CUES, *length, seed=i) for i in range(n)]
    )
    return TransformedEnv(base, Compose(InitTracker(), cell.make_tensordict_primer()))


def replay(policy, batch: TensorDict) -> torch.Tensor:
    """Recompute the logits of a [B, T] batch in recurrent mode, from stored inputs only."""
    inputs = batch.exclude(*OUTPUTS, "next").clone()
    with set_recurrent_mode(True), torch.no_grad():
        return policy(inputs)["logits"]


def collect(env, policy, frames_per_batch, batches):
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=-1)
    out = []
    for i, batch in enumerate(collector):
        out.append(batch.clone())
        if i + 1 == batches:
            break
    collector.shutdown()
    return out


@pytest.mark.parametrize("kind", list(SMALL))
def test_collector_rollout_replays_exactly_in_recurrent_mode(kind):
    """The swap test: one argument changes the cell; every cell passes the same rollout test."""
    torch.manual_seed(0)
    cell = cell_of(kind)
    policy = actor(cell)
    env = make_env(cell)
    check_env_specs(env)
    batches = collect(env, policy, frames_per_batch=3 * 20, batches=2)
    for batch in batches:  # batch 2 rows start mid-episode, from their stored state
        assert batch.names[-1] == "time"
        is_init = batch["is_init"].squeeze(-1)
        assert is_init[:, 1:].any(), "rows must hold several episodes"
        assert not (is_init == is_init[:1]).all(), "envs must reset at different steps"
        torch.testing.assert_close(replay(policy, batch), batch["logits"], atol=1e-4, rtol=1e-4)
    assert not batches[1]["is_init"][:, 0].all()


@pytest.mark.parametrize("kind", ["mamba2", "attention", "lstm"])
def test_slice_sampler_replays_exactly(kind):
    torch.manual_seed(0)
    cell = cell_of(kind)
    policy = actor(cell)
    batches = collect(make_env(cell), policy, frames_per_batch=3 * 20, batches=2)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(1000),
        sampler=SliceSampler(slice_len=4, traj_key=("collector", "traj_ids"), strict_length=True),
        batch_size=4 * 16,
    )
    for batch in batches:
        rb.extend(batch.reshape(-1))
    sample = rb.sample().reshape(16, 4)
    sample.names = [None, "time"]
    assert sample["is_init"][:, 0].all()  # SliceSampler marks every slice start ...
    stored = rb[:]["is_init"][sample["index"][:, 0]]
    assert not stored.all(), "... but some slices must start mid-episode"
    torch.testing.assert_close(replay(policy, sample), sample["logits"], atol=1e-4, rtol=1e-4)


def test_parallel_env_rollout_replays_exactly():
    cell = cell_of("mamba2")
    policy = actor(cell)
    env = make_env(cell, n=2, parallel=True)
    check_env_specs(env)
    (batch,) = collect(env, policy, frames_per_batch=2 * 16, batches=1)  # closes the env
    torch.testing.assert_close(replay(policy, batch), batch["logits"], atol=1e-4, rtol=1e-4)


def small_memory() -> RecurrentMemory:
    return RecurrentMemory(
        D,
        layers=("mamba2", "attention", "gated_deltanet2"),
        options={
            "mamba2": SMALL["mamba2"],
            "attention": SMALL["attention"],
            "gated_deltanet2": SMALL["gated_deltanet2"],
        },
        in_key="embed",
        out_key="features",
    )


def test_recurrent_memory_stack_in_a_collector():
    memory = small_memory()
    policy = actor(memory)
    batches = collect(make_env(memory), policy, frames_per_batch=3 * 20, batches=2)
    for batch in batches:
        assert ("recat", "memory", "block1", "k") in batch.keys(include_nested=True)
        torch.testing.assert_close(replay(policy, batch), batch["logits"], atol=1e-4, rtol=1e-4)


def test_kv_cache_kept_out_of_storage_with_whole_episode_slices():
    L = 6
    memory = small_memory()
    policy = actor(memory)
    env = make_env(memory, length=(L, L))
    collector = Collector(
        env,
        policy,
        frames_per_batch=3 * 2 * L,
        total_frames=-1,
        postproc=memory.exclude_cache_transform(),
    )
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(1000),
        sampler=SliceSampler(
            slice_len=L, traj_key=("collector", "traj_ids"), strict_length=True, init_key=None
        ),
        batch_size=L * 4,
    )
    for i, batch in enumerate(collector):
        rb.extend(batch.reshape(-1))
        if i == 1:
            break
    collector.shutdown()
    assert rb[:].get(("recat", "memory", "block1", "k"), None) is None  # not in storage
    assert rb[:].get(("recat", "memory", "block0", "ssm"), None) is not None
    sample = rb.sample().reshape(4, L)
    assert sample["is_init"][:, 0].all()
    torch.testing.assert_close(replay(policy, sample), sample["logits"], atol=1e-4, rtol=1e-4)
    # by default (TorchRL's) a missing cache reads as zeros; strict=True refuses a slice that
    # starts mid-episode without its cache, and says why
    replay(policy, sample[:, 1:])
    memory.strict = True
    with pytest.raises(KeyError, match=r"block1.*missing.*strict=True"):
        replay(policy, sample[:, 1:])


def test_start_token_marks_exactly_the_first_step_of_each_episode():
    """The token enters at a true episode start only: in sequential steps, in a recurrent row
    that holds two episodes, and not at a row that continues an episode from its state."""
    torch.manual_seed(0)
    with_token = MemoryCell("mamba2", D, in_key="x", out_key="y", d_state=8, head_dim=8)
    torch.nn.init.normal_(with_token.start_token)
    plain = MemoryCell(
        "mamba2", D, in_key="x", out_key="y", start_token=False, d_state=8, head_dim=8
    )
    plain.mixer.load_state_dict(with_token.mixer.state_dict())
    x = torch.randn(1, 6, D)
    is_init = torch.zeros(1, 6, 1, dtype=torch.bool)
    is_init[0, 0] = is_init[0, 3] = True
    shifted = x.clone()
    shifted[0, [0, 3]] += with_token.start_token.detach()
    with set_recurrent_mode(True), torch.no_grad():
        got = with_token(TensorDict(x=x, is_init=is_init, batch_size=[1, 6]))
        want = plain(TensorDict(x=shifted, is_init=is_init, batch_size=[1, 6]))["y"]
        torch.testing.assert_close(got["y"], want)
        with without_next_state(with_token):  # one scan with a reset at step 3
            one_pass = with_token(TensorDict(x=x, is_init=is_init, batch_size=[1, 6]))["y"]
        torch.testing.assert_close(one_pass, want, atol=1e-5, rtol=1e-5)
        # steps 4-5 as a replayed slice: it starts mid-episode from the state stored after
        # step 3, with is_init set at its start (as SliceSampler marks slice starts)
        head = with_token(TensorDict(x=x[:, :4], is_init=is_init[:, :4], batch_size=[1, 4]))
        slice_init = torch.tensor([[[True], [False]]])
        tail = TensorDict(x=x[:, 4:], is_init=slice_init, batch_size=[1, 2])
        for key in with_token.state_keys():
            tail[key] = head["next", key][:, 3:].expand(1, 2, *head["next", key].shape[2:])
        torch.testing.assert_close(with_token(tail)["y"], want[:, 4:], atol=1e-5, rtol=1e-5)
    td = TensorDict(x=x[:, 0], is_init=is_init[:, 0], batch_size=[1])
    with torch.no_grad():
        steps = []
        for t in range(6):
            td["x"], td["is_init"] = x[:, t], is_init[:, t]
            td = with_token(td)
            steps.append(td["y"])
            td = td.exclude("y").update(td["next"]).exclude("next")
    torch.testing.assert_close(torch.stack(steps, 1), want, atol=1e-5, rtol=1e-5)


def test_bad_input_names_the_key():
    cell = cell_of("mamba2")
    td = TensorDict(
        {"embed": torch.randn(2, D), "is_init": torch.zeros(2, 1, dtype=torch.bool)}, [2]
    )
    cell(td.clone())  # TorchRL's default: an absent state is the zero state
    cell.strict = True  # opt-in: refuse it mid-episode
    with pytest.raises(KeyError, match=r"\('mem', 'ssm'\).*make_tensordict_primer"):
        cell(td.clone())
    td["is_init"][:] = True
    cell(td.clone())  # at episode starts an absent state is the zero state, also strict
    bad = td.clone()
    bad["mem", "ssm"] = torch.zeros(2, 3, 8, 8)
    bad["mem", "conv"] = torch.zeros(2, 3, cell.mixer.conv.channels)
    with pytest.raises(ValueError, match=r"\('mem', 'ssm'\): expected state shape \[2, 4, 8, 8\]"):
        cell(bad)
    with pytest.raises(KeyError, match="is_init.*InitTracker"):
        cell(td.exclude("is_init"))
    seq = TensorDict(
        {"embed": torch.randn(2, 5, D), "is_init": torch.ones(2, 5, 1, dtype=torch.bool)}, [2, 5]
    )
    seq.names = [None, "time"]
    with pytest.raises(ValueError, match="outside recurrent mode.*strict=True.*set_recurrent_mode"):
        cell(seq)
    cell.strict = False
    assert cell(seq)["features"].shape == (2, 5, D)  # TorchRL's default: every dim is batch
    cell.strict = True
    with pytest.raises(ValueError, match="'embed': expected shape"):
        cell(TensorDict({"embed": torch.randn(2, D + 1), "is_init": td["is_init"]}, [2]))


def test_primer_from_another_module_is_caught():
    cell = cell_of("mamba2")
    other = MemoryCell(
        "mamba2",
        D,
        in_key="embed",
        out_key="features",
        state_key_prefix=("mem",),
        d_state=4,
        head_dim=8,
    )
    env = make_env(other)  # the env primes states for `other`
    td = env.reset()
    td["embed"] = torch.randn(3, D)
    td["is_init"][:] = False
    with pytest.raises(ValueError, match=r"\('mem', 'ssm'\).*primer from another module"):
        cell(td)


def test_paper_preset_structure_and_keys():
    with torch.device("meta"):
        memory = RecurrentMemory.from_preset("paper")
    stack = memory.mixer
    assert stack.layers == ("mamba2",) * 3 + ("attention",) + ("mamba2",) * 2
    assert stack.ffn_flags == (False, False, False, True, False, False)
    assert stack.d_model == 768 and stack.mixers[0].d_state == 128
    assert memory.in_keys[0] == ("recat", "z") and memory.out_keys[0] == ("recat", "m")
    assert ("recat", "memory", "block0", "ssm") in memory.state_keys()
    assert set(memory.cache_keys(include_next=False)) == {
        ("recat", "memory", "block3", k) for k in ("k", "v", "length", "pos")
    }


@pytest.mark.parametrize("rule", ["mamba3", "gated_deltanet", "gated_deltanet2"])
def test_preset_rules_are_parameter_matched(rule):
    from recat_rl.nn import count_parameters

    ref = RecurrentMemory.from_preset("small")
    other = RecurrentMemory.from_preset("small", rule=rule)
    assert other.mixer.layers[0] == rule
    assert abs(count_parameters(other) / count_parameters(ref) - 1) < 0.05
    shallow = RecurrentMemory.from_preset("small", num_blocks=2, attention_block=1)
    assert shallow.mixer.layers == ("mamba2", "attention")


def test_memory_cell_is_exported():
    assert MemoryCell is _MemoryCell
