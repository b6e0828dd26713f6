"""MemoryCell as a drop-in for TorchRL's GRUModule / LSTMModule.

TorchRL's recurrent-module tests (pytorch/rl ``test/modules/test_rnn.py``, the recurrent cases
of its collector and objective tests) check a set of behaviours; each is restated here in our
words and run with the same assertions against TorchRL's own ``GRUModule`` and ``LSTMModule``
and against a ``MemoryCell`` of every update rule. The envs, primers, collectors and value
estimators are TorchRL's; the env is the repo's ``CueRecallEnv``.
"""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import Compose, InitTracker, SerialEnv, TransformedEnv
from torchrl.envs.utils import step_mdp
from torchrl.modules import set_recurrent_mode
from torchrl.objectives.value import GAE

from recat_rl.envs.cue_recall import CueRecallEnv
from recat_rl.modules import make_memory_cell

D, CUES = 8, 2
LAYOUTS = {
    "gru": {},
    "lstm": {},
    "mamba2": dict(d_state=4, head_dim=4),
    "mamba3": dict(d_state=4, head_dim=4),
    "gated_deltanet": dict(num_heads=2),
    "gated_deltanet2": dict(num_heads=2),
    "attention": dict(num_heads=2, max_context=6),  # shorter than the rows: the window slides
}
MODULES = list(LAYOUTS)
TOL = dict(atol=2e-5, rtol=1e-4)


def cell_of(kind: str, seed: int = 0):
    torch.manual_seed(seed)
    return make_memory_cell(
        kind, D, in_key="x", out_key="y", state_key_prefix=("m",), **LAYOUTS[kind]
    )


def state_keys(cell) -> list[tuple]:
    """The root state keys of any of the modules (their ``("next", key)`` outputs)."""
    return [k[1:] for k in cell.out_keys[1:]]


def zero_state(cell, batch: tuple[int, ...]) -> dict:
    spec = cell.make_tensordict_primer().primers
    return {k: spec[k].zero(torch.Size(batch)) for k in state_keys(cell)}


def sequence(batch: int, T: int, resets: dict[int, list[int]] | None = None) -> TensorDict:
    """``[batch, T]`` random inputs; ``is_init`` at ``t = 0`` and at ``resets[row]``."""
    td = TensorDict(
        {"x": torch.randn(batch, T, D), "is_init": torch.zeros(batch, T, 1, dtype=torch.bool)},
        [batch, T],
    )
    td["is_init"][:, 0] = True
    for row, ts in (resets or {}).items():
        td["is_init"][row, ts] = True
    return td


def step_by_step(cell, seq: TensorDict, state0: dict | None = None):
    """Run ``seq [B, T]`` one sequential call per step, carrying ``("next", state)`` with
    ``step_mdp``. Returns the outputs ``[B, T, D]``, the states stored at the root of every step
    (zeros at ``is_init``, as a collector's primer stores them) and the ``("next", state)`` of
    every step."""
    B, T = seq.shape
    td = TensorDict({"x": seq["x"][:, 0], "is_init": seq["is_init"][:, 0]}, [B])
    td.update(state0 or zero_state(cell, (B,)))
    ys, stored, nxt = [], [], []
    for t in range(T):
        if t:
            td = step_mdp(td, keep_other=True, exclude_action=False)
            td["x"], td["is_init"] = seq["x"][:, t], seq["is_init"][:, t]
        init = td["is_init"].squeeze(-1)
        for k in state_keys(cell):  # what a collector stores at a reset: the primer's zeros
            v = td[k]
            td[k] = torch.where(init.view(-1, *[1] * (v.dim() - 1)), torch.zeros_like(v), v)
        stored.append(td.select(*state_keys(cell)).clone())
        cell(td)
        ys.append(td["y"])
        nxt.append(td["next"].select(*state_keys(cell)).clone())
    return torch.stack(ys, 1), torch.stack(stored, 1), torch.stack(nxt, 1)


def recurrent(cell, td: TensorDict) -> TensorDict:
    with set_recurrent_mode(True):
        return cell(td.clone())


def piece_ends(is_init: torch.Tensor) -> torch.Tensor:
    """``[B, T]``: the last step of every trajectory piece (before an ``is_init``, and at T-1)."""
    is_init = is_init.squeeze(-1)
    return torch.cat([is_init[:, 1:], torch.ones_like(is_init[:, :1])], dim=1)


@pytest.mark.parametrize("kind", MODULES)
def test_missing_state_reads_as_zeros(kind):
    cell = cell_of(kind)
    td = TensorDict(
        {"x": torch.randn(3, D), "is_init": torch.tensor([[True], [False], [False]])}, [3]
    )
    without = cell(td.clone())
    with_zeros = cell(td.clone().update(zero_state(cell, (3,))))
    torch.testing.assert_close(without["y"], with_zeros["y"])
    for k in state_keys(cell):
        torch.testing.assert_close(without[("next", *k)], with_zeros[("next", *k)])
    seq = sequence(2, 5, {1: [3]})
    seq["is_init"][0, 0] = False  # mid-episode too
    torch.testing.assert_close(
        recurrent(cell, seq)["y"],
        recurrent(cell, seq.clone().update(zero_state(cell, (2, 5))))["y"],
    )


@pytest.mark.parametrize("kind", MODULES)
def test_is_init_zeroes_a_stored_state_in_sequential_mode(kind):
    cell = cell_of(kind)
    _, _, carried = step_by_step(cell, sequence(2, 3))
    td = TensorDict({"x": torch.randn(2, D), "is_init": torch.tensor([[True], [False]])}, [2])
    fresh = cell(td.clone().update(zero_state(cell, (2,))))["y"]
    got = cell(td.clone().update({k: v[:, -1] for k, v in carried.items()}))["y"]
    torch.testing.assert_close(got[0], fresh[0])  # episode start: the stored state is ignored
    assert not torch.allclose(got[1], fresh[1])  # mid-episode: it is used


@pytest.mark.parametrize("kind", MODULES)
def test_single_steps_carry_state_through_step_mdp(kind):
    cell = cell_of(kind)
    seq = sequence(2, 9)
    y, _, nxt = step_by_step(cell, seq)
    out = recurrent(cell, seq)
    torch.testing.assert_close(out["y"], y, **TOL)
    for k in state_keys(cell):
        torch.testing.assert_close(out[("next", *k)][:, -1], nxt[k][:, -1], **TOL)


RESETS = {"one_row": (1, {0: [3, 7]}), "staggered_rows": (3, {0: [4], 1: [2, 3, 8], 2: []})}


@pytest.mark.parametrize("pattern", list(RESETS))
@pytest.mark.parametrize("kind", MODULES)
def test_resets_mid_sequence_match_step_by_step(kind, pattern):
    cell = cell_of(kind)
    batch, resets = RESETS[pattern]
    seq = sequence(batch, 10, resets)
    y, stored, _ = step_by_step(cell, seq)
    replay = recurrent(cell, seq.clone().update(stored))  # as a collector batch stores it
    torch.testing.assert_close(replay["y"], y, **TOL)
    # the same without stored states: a missing state is the zero state a reset stores
    torch.testing.assert_close(recurrent(cell, seq)["y"], y, **TOL)
    if hasattr(cell, "next_state"):  # MemoryCell without next-state grids: one scan with resets
        cell.next_state = False
        torch.testing.assert_close(recurrent(cell, seq.clone().update(stored))["y"], y, **TOL)


@pytest.mark.parametrize("kind", MODULES)
def test_next_state_is_exact_at_every_piece_end_and_zero_elsewhere(kind):
    cell = cell_of(kind)
    seq = sequence(3, 10, {0: [4], 1: [2, 3, 8]})
    _, stored, nxt = step_by_step(cell, seq)
    replay = recurrent(cell, seq.clone().update(stored))
    ends = piece_ends(seq["is_init"])
    assert ends.sum() == 3 + 4
    for k in state_keys(cell):
        got = replay[("next", *k)]
        torch.testing.assert_close(got[ends], nxt[k][ends], **TOL)
        assert not got[~ends].any()


@pytest.mark.parametrize("kind", MODULES)
def test_flat_slice_sample_equals_batched_slices(kind):
    """A SliceSampler sample is flat ``[B*T]`` before reshaping, with ``is_init`` at every slice
    start and the carried state stored there: both shapes give the same outputs, equal to
    continuing each slice step by step from its stored state."""
    cell = cell_of(kind)
    B, T = 3, 6
    _, _, carried = step_by_step(cell, sequence(B, 4))  # mid-episode states
    slices = sequence(B, T)  # [B, T]: one piece per row; flat: a piece per slice
    stored = {
        k: torch.zeros_like(v[:, :1]).expand(B, T, *v.shape[2:]).clone() for k, v in carried.items()
    }
    for k in stored:
        stored[k][:, 0] = carried[k][:, -1]
    slices.update(stored)
    batched = recurrent(cell, slices)
    flat = recurrent(cell, slices.reshape(-1))
    torch.testing.assert_close(flat["y"].reshape(B, T, D), batched["y"])
    for k in state_keys(cell):
        torch.testing.assert_close(
            flat[("next", *k)].reshape(batched[("next", *k)].shape), batched[("next", *k)]
        )
    cont = slices.clone()
    cont["is_init"][:, 0] = False  # the slice start is not an episode start
    y, _, _ = step_by_step(cell, cont, {k: v[:, -1] for k, v in carried.items()})
    torch.testing.assert_close(batched["y"], y, **TOL)


@pytest.mark.parametrize("mode", ["sequential", "recurrent"])
@pytest.mark.parametrize("kind", MODULES)
def test_vmap_over_stacked_parameters(kind, mode):
    """TorchRL's ensembles and functional losses: parameters stacked with ``from_modules`` and
    the module called under ``torch.vmap``; each slice equals the module with those weights."""
    cells = [cell_of(kind, seed) for seed in (0, 1)]
    if kind in ("gru", "lstm"):
        cells = [c.make_python_based() for c in cells]  # cuDNN's kernels have no vmap rule
    params = TensorDict.from_modules(*cells, as_module=True)
    td = sequence(2, 7, {0: [3]}) if mode == "recurrent" else sequence(3, 1)[:, 0]
    recurrent_mode = mode == "recurrent"

    def call(p, data):
        with p.to_module(cells[0]), set_recurrent_mode(recurrent_mode):
            return cells[0](data.clone())["y"]

    got = torch.vmap(call, (0, None))(params, td)
    for i, c in enumerate(cells):
        with set_recurrent_mode(recurrent_mode):
            torch.testing.assert_close(got[i], c(td.clone())["y"], **TOL)


@pytest.mark.parametrize("kind", MODULES)
def test_time_dim_outside_recurrent_mode_is_batch(kind):
    cell = cell_of(kind)
    seq = sequence(2, 5, {0: [2]})
    seq.update(step_by_step(cell, seq)[1])
    seq.names = [None, "time"]
    out = cell(seq.clone())
    flat = cell(seq.reshape(-1))
    torch.testing.assert_close(out["y"].reshape(-1, D), flat["y"])


def agent(cell):
    """An actor-critic around any memory cell: ``logits``, ``action`` and ``state_value``."""
    embed = TensorDictModule(torch.nn.Linear(CUES + 1, D), ["observation"], ["x"])
    value = TensorDictModule(torch.nn.Linear(D, 1), ["y"], ["state_value"])
    logits = TensorDictModule(torch.nn.Linear(D, CUES), ["y"], ["logits"])
    pick = TensorDictModule(
        lambda lg: torch.nn.functional.one_hot(lg.argmax(-1), CUES), ["logits"], ["action"]
    )
    return TensorDictSequential(embed, cell, logits, value, pick), TensorDictSequential(
        embed, cell, value
    )


def make_env(cell, n: int = 3):
    factories = [functools.partial(CueRecallEnv, CUES, 3, 6, seed=i) for i in range(n)]
    return TransformedEnv(
        SerialEnv(n, factories), Compose(InitTracker(), cell.make_tensordict_primer())
    )


def replay_logits(policy, batch):
    inputs = batch.exclude("y", "logits", "action", "state_value", "next").clone()
    with set_recurrent_mode(True), torch.no_grad():
        return policy(inputs)["logits"]


def assert_staggered(batch):
    is_init = batch["is_init"].squeeze(-1)
    assert is_init[:, 1:].any() and not (is_init == is_init[:1]).all()


@pytest.mark.parametrize("kind", MODULES)
def test_serial_env_rollout_with_staggered_resets_replays_in_recurrent_mode(kind):
    cell = cell_of(kind)
    policy, _ = agent(cell)
    env = make_env(cell)
    with torch.no_grad():
        rollout = env.rollout(14, policy, break_when_any_done=False)
    env.close()
    assert_staggered(rollout)
    torch.testing.assert_close(replay_logits(policy, rollout), rollout["logits"], **TOL)


def collect(cell, policy, batches: int = 2, steps: int = 12):
    collector = Collector(make_env(cell), policy, frames_per_batch=3 * steps, total_frames=-1)
    out = []
    for batch in collector:
        out.append(batch.clone())
        if len(out) == batches:
            break
    collector.shutdown()
    return out


@pytest.mark.parametrize("kind", MODULES)
def test_collector_batch_replays_in_recurrent_mode(kind):
    cell = cell_of(kind)
    policy, _ = agent(cell)
    batches = collect(cell, policy)
    assert not batches[1]["is_init"][:, 0].all()  # the second batch starts mid-episode
    assert_staggered(batches[1])
    for batch in batches:
        assert batch["is_init"][:, 1:].any()
        torch.testing.assert_close(replay_logits(policy, batch), batch["logits"], **TOL)


@pytest.mark.parametrize("kind", MODULES)
def test_gae_shifted_and_unshifted_through_a_recurrent_value_network(kind):
    """GAE calls the value network on the root and on the ``"next"`` tensordicts in recurrent
    mode (unshifted: two calls; shifted: one over the root steps and the last next step); the
    values it computes are the ones the rollout computed step by step."""
    cell = cell_of(kind)
    policy, critic = agent(cell)
    _, batch = collect(cell, policy)
    collected = batch["state_value"].clone()
    cont = ~batch["next", "done"].squeeze(-1)
    cont[:, -1] = False  # the value after the last step was not computed by the rollout
    for shifted in (False, True):
        # unshifted GAE vmaps the network over [root, next] unless told not to; GRUModule's
        # is_init split is data-dependent control flow too, so TorchRL needs deactivate_vmap
        gae = GAE(gamma=0.9, lmbda=0.8, value_network=critic, shifted=shifted, deactivate_vmap=True)
        data = batch.exclude("state_value", ("next", "state_value"))
        with set_recurrent_mode(True), torch.no_grad():
            gae(data)
        torch.testing.assert_close(data["state_value"], collected, **TOL)
        nxt = data["next", "state_value"][:, :-1][cont[:, :-1]]
        torch.testing.assert_close(nxt, collected[:, 1:][cont[:, :-1]], **TOL)
        assert torch.isfinite(data["advantage"]).all()


@pytest.mark.parametrize("kind", MODULES)
def test_non_finite_input_spoils_no_step_before_it_nor_after_the_next_reset(kind):
    """One NaN at t=4 (row 0, reset at t=7) and one inf at t=1 (row 1), in both modes."""
    cell = cell_of(kind)
    seq = sequence(2, 10, {0: [7]})
    seq["x"][0, 4, 0] = float("nan")
    seq["x"][1, 1, 0] = float("inf")
    y_steps, stored, _ = step_by_step(cell, seq)
    y_rec = recurrent(cell, seq.clone().update(stored))["y"]
    for y in (y_steps, y_rec):
        assert torch.isfinite(y[0, :4]).all() and torch.isfinite(y[0, 7:]).all()
        assert not torch.isfinite(y[0, 4]).all()
        assert torch.isfinite(y[1, 0]).all()
