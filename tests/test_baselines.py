"""Baselines and sweeps (issue 9): every method of ``METHODS`` builds, trains one step and rolls
out in a TorchRL collector over a PyBullet task; parameter counts are the claimed ones; the
short-history window sees only its window; ShortHistory and the gated retrieval memory give the
same outputs step by step and in recurrent mode; old ``config.json`` files load.

Claimed memory parameter counts at the ``tiny`` preset (width 64; ``python -m
recat_rl.training.methods tiny small`` prints the whole table):

=================  ==========  =====================================================
method             memory      claim
=================  ==========  =====================================================
recat              190,424     5 x Mamba-2 + causal attention with FFN (block 3)
recurrent_only     202,128     6 x Mamba-2, FFN in block 3
lstm / gru         ~202,128    6 x LSTM / GRU, each within 5% of a Mamba-2 block
rule_*             ~190,424    within 5% of recat (rules matched to Mamba-2 per block)
attention_only     131,904     6 x causal attention, FFN in block 3 (not matched)
depth2             mamba2 + attention with FFN
short_history      0           a window of features, no parameters
gated_retrieval    25,217      q / kv / out projections, 2 norms, the gate MLP
=================  ==========  =====================================================
"""

from __future__ import annotations

import functools
import json

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.modules import set_recurrent_mode

from recat_rl import keys
from recat_rl.baselines.history import ShortHistory
from recat_rl.baselines.retrieval.memory import GatedRetrievalMemory
from recat_rl.envs.torchrl_env import make_env
from recat_rl.modules.action_queue import QUEUE_CHUNK, QUEUE_POSITION
from recat_rl.modules.configuration import DecoderConfig, MemoryConfig, PolicyConfig
from recat_rl.training.methods import METHODS, method_config

BASE = PolicyConfig(preset="tiny", cameras=("side",), decoder=DecoderConfig(decoder_steps=4))
MEMORY_PARAMS = {
    "recat": 190_424,
    "recurrent_only": 202_128,
    "attention_only": 131_904,
    "short_history": 0,
    "gated_retrieval": 25_217,
    "no_memory": 0,
    "diffusion_policy": 0,
}


@functools.cache  # one policy per method for the whole module (counts do not change in training)
def build(name: str):
    torch.manual_seed(0)
    policy = method_config(name, BASE).build()
    policy.set_normalization({"min": -0.3 * torch.ones(8), "max": 0.3 * torch.ones(8)}, "min_max")
    return policy


def memory_params(policy) -> int:
    memory = getattr(policy, "memory", None)  # DiffusionPolicy has none
    return 0 if memory is None else sum(p.numel() for p in memory.parameters())


def episodes(B: int = 2, T: int = 6, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            keys.image("side"): torch.randint(
                0, 256, (B, T, 3, 32, 32), dtype=torch.uint8, generator=g
            ),
            keys.STATE: torch.randn(B, T, 8, generator=g),
            keys.ACTION: 0.1 * torch.randn(B, T, 8, generator=g),
            keys.IS_INIT: torch.zeros(B, T, 1, dtype=torch.bool),
        },
        batch_size=[B, T],
    )
    td[keys.IS_INIT][:, 0] = True
    td[keys.IS_INIT][B - 1, T // 2] = True  # a second episode inside the last row
    td[keys.INSTRUCTION] = NonTensorStack.from_list([["transfer two scoops"] * T] * B)
    return td


@pytest.mark.parametrize("name", list(METHODS))
def test_method_builds_trains_one_step_and_rolls_out_in_a_collector(name):
    policy = build(name).train()
    params = [p for p in policy.parameters() if p.requires_grad]
    before = [p.detach().clone() for p in params]
    opt = torch.optim.AdamW(params, lr=1e-3)
    loss = policy.loss(episodes(), generator=torch.Generator().manual_seed(0))
    loss.backward()
    opt.step()
    assert torch.isfinite(loss)
    changed = [not torch.equal(b, p) for b, p in zip(before, params, strict=True)]
    assert sum(changed) > len(changed) / 2  # most tensors moved (adaLN-Zero ones may not)
    if memory_params(policy):  # the memory itself learns
        mem = {id(p) for p in policy.memory.parameters()}
        assert any(c for p, c in zip(params, changed, strict=True) if id(p) in mem)

    policy.eval()
    env = TransformedEnv(make_env("count", image_size=32, render_images=True, max_steps=5))
    env.append_transform(policy.make_tensordict_primer())
    env.set_seed(0)
    collector = Collector(env, policy, frames_per_batch=8, total_frames=-1)
    batch = next(iter(collector)).clone()
    collector.shutdown()
    env.close()
    assert batch[keys.ACTION].shape == (8, 8) and torch.isfinite(batch[keys.ACTION]).all()
    assert batch[keys.IS_INIT].squeeze(-1)[1:].any()  # an episode starts inside the batch
    if isinstance(getattr(policy, "memory", None), (ShortHistory, GatedRetrievalMemory)):
        # the collected step-by-step outputs are what one recurrent pass gives
        out_key = policy.memory.out_keys[0]
        inputs = batch.select(*policy.encoder.in_keys, keys.IS_INIT, *policy.memory.state_keys())
        with set_recurrent_mode(True), torch.no_grad():
            policy.encoder(inputs)
            policy.memory(inputs)
        torch.testing.assert_close(inputs[out_key], batch[out_key], atol=1e-5, rtol=1e-5)


def test_parameter_counts_are_the_claimed_ones():
    memory = {name: memory_params(build(name)) for name in METHODS}
    for name, n in MEMORY_PARAMS.items():
        assert memory[name] == n, name
    # per block matched to Mamba-2: the rules against recat, LSTM / GRU against recurrent_only
    for name in ("rule_mamba3", "rule_gated_deltanet", "rule_gated_deltanet2"):
        assert abs(memory[name] / memory["recat"] - 1) < 0.05, name
    for name in ("lstm", "gru"):
        assert abs(memory[name] / memory["recurrent_only"] - 1) < 0.05, name
    assert memory["depth2"] < memory["recat"] / 2
    # a larger d_state, a larger memory; the decoder and encoder are the same in every method
    assert memory["dstate16"] == memory["recat"]  # the tiny preset's state size is 16
    sizes = [memory[f"dstate{n}"] for n in (16, 32, 64, 128, 256)]
    assert sizes == sorted(set(sizes))
    assert build("short_history").num_parameters()[0] == build("no_memory").num_parameters()[0] + (
        build("recat").decoder.num_parameters()[0] - build("no_memory").decoder.num_parameters()[0]
    )


def test_the_parameter_table_prints_from_a_fresh_interpreter():
    """``python -m recat_rl.training.methods`` registers the baselines itself (a fresh process
    has not imported them)."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "recat_rl.training.methods", "tiny"],
        capture_output=True, text=True, timeout=300, check=True,
    ).stdout  # fmt: skip
    rows = {line.split(" | ")[0].strip("| ") for line in out.splitlines()[2:]}
    assert rows == set(METHODS)


def window_actions(policy, td: TensorDict, t: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The decoder's input window at step ``t`` and the chunk it samples (fixed noise)."""
    td = td.clone()
    with set_recurrent_mode(True), torch.no_grad():
        policy.encoder(td)
        policy.memory(td)
    window = td[keys.HISTORY_FEATURES][:, t]
    chunk = policy.decoder.sample(
        td[keys.Z][:, t], window, generator=torch.Generator().manual_seed(0)
    )
    return window, chunk


def test_short_history_sees_only_its_window():
    policy = method_config("short_history", BASE).build().eval()
    with torch.no_grad():  # as after training: adaLN-Zero starts with every m path closed
        for p in policy.decoder.parameters():
            if not p.any():
                p.normal_(0.0, 0.1)
    T, t = 72, 71  # the window of step 71: steps 1, 11, ..., 71
    td = episodes(B=1, T=T)
    td[keys.IS_INIT][:] = False
    td[keys.IS_INIT][:, 0] = True
    base_window, base_chunk = window_actions(policy, td, t)
    for cue, inside in ((5, False), (0, False), (70, False), (11, True), (61, True)):
        cued = td.clone()
        cued[keys.image("side")][:, cue] = 255 - cued[keys.image("side")][:, cue]
        window, chunk = window_actions(policy, cued, t)
        assert torch.equal(window, base_window) is not inside, cue
        assert torch.equal(chunk, base_chunk) is not inside, cue


def test_short_history_decoder_ignores_the_empty_window_slots():
    policy = method_config("short_history", BASE).build().eval()
    policy.set_normalization({"mean": torch.zeros(8), "std": torch.ones(8)})
    with torch.no_grad():
        for p in policy.decoder.parameters():
            if not p.any():
                p.normal_(0.0, 0.1)
    queue, W, D = policy.queue, BASE.memory.history_window, policy.encoder.config.width
    assert queue.m_valid_key == keys.HISTORY_VALID

    def first_action(window: torch.Tensor) -> torch.Tensor:
        td = TensorDict(
            {
                keys.Z: torch.ones(1, D),
                keys.HISTORY_FEATURES: window,
                keys.HISTORY_VALID: torch.arange(W).view(1, W) >= W - 2,  # 2 real frames
                keys.IS_INIT: torch.ones(1, 1, dtype=torch.bool),
                QUEUE_CHUNK: torch.zeros(1, policy.decoder.horizon, 8),
                QUEUE_POSITION: torch.zeros(1, dtype=torch.long),
            },
            [1],
        )
        queue.seed(0)
        return queue(td)[keys.ACTION]

    window = torch.randn(1, W, D)
    base = first_action(window)
    empty = window.clone()
    empty[:, : W - 2] = torch.randn(1, W - 2, D)  # what the masked slots hold does not matter
    assert torch.equal(first_action(empty), base)
    real = window.clone()
    real[:, -1] += 1.0
    assert not torch.equal(first_action(real), base)


def stored_state_rows(module, N: int, T: int, width: int) -> tuple[TensorDict, TensorDict]:
    """Rows of ``T`` steps: row 0 a fresh episode, row 1 one that restarts at ``T // 2``, row 2
    continuing the stored state of a 9-step run (no ``is_init`` at its first step)."""
    pre = TensorDict({keys.Z: torch.randn(N, 9, width), keys.IS_INIT: torch.ones(N, 9, 1).bool()})
    pre.batch_size = [N, 9]
    pre[keys.IS_INIT][:, 1:] = False
    with set_recurrent_mode(True):
        module(pre)
    td = TensorDict({keys.Z: torch.randn(N, T, width), keys.IS_INIT: torch.zeros(N, T, 1).bool()})
    td.batch_size = [N, T]
    td[keys.IS_INIT][:2, 0] = True
    td[keys.IS_INIT][1, T // 2] = True
    for k in module.state_keys():
        last = pre[("next", *k)][:, -1]
        td[k] = torch.zeros(N, T, *last.shape[1:], dtype=last.dtype)
        td[k][2, 0] = last[2]
    return td


def step_by_step(module, td: TensorDict) -> TensorDict:
    """Run ``module`` one step at a time, carrying its ``("next", key)`` state."""
    state = {k: td[k][:, 0] for k in module.state_keys()}
    outs = []
    for t in range(td.shape[1]):
        step = td[:, t].clone()
        step.update(state)
        module(step)
        state = {k: step[("next", *k)] for k in module.state_keys()}
        outs.append(step)
    return torch.stack(outs, 1)


@pytest.mark.parametrize(
    "module",
    [
        ShortHistory(8, window=3, stride=2),
        ShortHistory(8, window=4, stride=3),
        GatedRetrievalMemory(8, capacity=3, write_every=2, num_heads=2),
        GatedRetrievalMemory(8, capacity=16, write_every=1, num_heads=2),
    ],
    ids=["history-3x2", "history-4x3", "retrieval-3-every-2", "retrieval-16-every-1"],
)
def test_recurrent_mode_equals_step_by_step_with_resets_and_stored_state(module):
    module.eval()
    if isinstance(module, GatedRetrievalMemory):  # open the gate at init so m is not all zero
        torch.nn.init.constant_(module.retrieval.gate[-1].bias, 1.0)
    td = stored_state_rows(module, 3, 15, 8)
    with set_recurrent_mode(True):
        seq = module(td.clone())
    steps = step_by_step(module, td)
    out_keys = [k for k in module.out_keys if k[0] != "next"]
    for k in out_keys:
        torch.testing.assert_close(seq[k], steps[k], atol=1e-6, rtol=1e-6)
    read = seq[out_keys[0]].flatten(2).abs().sum(-1) > 0
    assert read[~td[keys.IS_INIT].squeeze(-1)].all()  # every step but episode starts reads
    for k in module.state_keys():  # the "next" state is exact at the last step
        assert torch.equal(seq[("next", *k)][:, -1], steps[("next", *k)][:, -1]), k
    # the reset in row 1 forgets the first half: changing it changes nothing after the reset
    changed = td.clone()
    changed[keys.Z][1, : 15 // 2] += 1.0
    with set_recurrent_mode(True):
        again = module(changed)
    torch.testing.assert_close(again[out_keys[0]][1, 15 // 2 :], seq[out_keys[0]][1, 15 // 2 :])


def test_short_history_window_slots_and_validity():
    hist = ShortHistory(1, window=8, stride=10)
    z = torch.arange(80.0).view(1, 80, 1)
    td = TensorDict({keys.Z: z, keys.IS_INIT: torch.zeros(1, 80, 1).bool()}, [1, 80])
    td[keys.IS_INIT][0, 0] = True
    with set_recurrent_mode(True):
        hist(td)
    assert td[keys.HISTORY_FEATURES][0, 79, :, 0].tolist() == [9, 19, 29, 39, 49, 59, 69, 79]
    assert td[keys.HISTORY_VALID][0, 25].tolist() == [False] * 5 + [True] * 3  # 5, 15, 25
    assert td[keys.HISTORY_FEATURES][0, 25, :5].abs().sum() == 0
    assert td[("next", *keys.HISTORY_BUFFER)].shape == (1, 80, 70, 1)


def test_gate_is_binary_and_straight_through_in_training():
    mem = GatedRetrievalMemory(8, capacity=4, write_every=1, num_heads=2).train()
    td = stored_state_rows(mem, 3, 10, 8)
    with set_recurrent_mode(True):
        mem(td)
    gate = td[keys.RETRIEVAL_GATE]
    assert set(gate.detach().flatten().tolist()) <= {0.0, 1.0}
    td[keys.M].sum().backward()
    assert mem.retrieval.gate[-1].bias.grad.abs() > 0  # the hard gate passes a gradient


def test_old_config_json_with_a_bool_memory_still_loads(tmp_path):
    old = {"preset": "tiny", "cameras": ["side"], "decoder_steps": 4, "memory": False}
    path = tmp_path / "config.json"  # a flat config.json written before the memory kinds
    path.write_text(json.dumps(old))
    cfg = PolicyConfig.from_dict(json.loads(path.read_text()))
    assert cfg.memory.kind == "none" and cfg.build().memory is None
    assert PolicyConfig.from_dict({**old, "memory": True}).memory.kind == "recat"


def test_bad_method_and_config_values_are_clear_errors():
    with pytest.raises(ValueError, match="did you mean 'gated_retrieval'"):
        method_config("gated_retreival", BASE)
    with pytest.raises(ValueError, match="memory.kind: unknown 'transformer'"):
        PolicyConfig(memory=MemoryConfig(kind="transformer"))
    with pytest.raises(
        ValueError, match="memory.rule: 'mamba3' has no effect on memory.kind='lstm'"
    ):
        PolicyConfig(preset="tiny", memory=MemoryConfig(kind="lstm", rule="mamba3"))
    with pytest.raises(ValueError, match="memory.kind='none' has no memory path"):
        PolicyConfig(memory=MemoryConfig(kind="none"), decoder=DecoderConfig(conditioning="adaln"))
