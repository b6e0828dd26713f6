"""ReCATPolicy: rollouts in collectors over the PyBullet tasks, replanning, reproducibility,
training by flow matching, conditioning variants, presets and bad input."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.collectors import Collector
from torchrl.envs import InitTracker, SerialEnv, TransformedEnv
from torchrl.modules import set_recurrent_mode

from recat_rl import keys
from recat_rl.envs.torchrl_env import TaskEnvFactory
from recat_rl.modules.configuration import MemoryConfig
from recat_rl.modules.encoder import ObservationEncoder
from recat_rl.modules.memory import RecurrentMemory
from recat_rl.modules.policy import ReCATPolicy, chunk_targets
from recat_rl.nn.decoder.transformer import CONDITIONINGS, FlowMatchingDecoder

CAMS, STATE_DIM, ACTION_DIM, W = ("side", "wrist"), 8, 8, 64
MEMORY_KEY = ("recat", "memory", "block0", "ssm")


def tiny_policy(conditioning: str = "cross_attention", memory: bool = True, **kw) -> ReCATPolicy:
    """The small preset's structure at width 64, 32x32 images: fast enough for CPU tests."""
    torch.manual_seed(0)
    encoder = ObservationEncoder.from_preset(
        "small",
        cameras=CAMS,
        state_dim=STATE_DIM,
        width=W,
        image_size=32,
        grid=4,
        num_global=4,
        window=2,
        mixer_options={"mamba2": {"d_state": 16, "head_dim": 16}},
    )
    mem = (
        RecurrentMemory(
            W,
            ("mamba2", "attention"),
            options={
                "mamba2": dict(d_state=16, head_dim=16),
                "attention": dict(num_heads=2, max_context=64),
            },
        )
        if memory
        else None
    )
    decoder = FlowMatchingDecoder(
        ACTION_DIM,
        cond_dim=W,
        d_model=W,
        num_blocks=2,
        num_heads=2,
        horizon=8,
        conditioning=conditioning if memory else "none",
    )
    policy = ReCATPolicy(encoder, mem, decoder, **kw).eval()
    policy.set_normalization({"mean": torch.zeros(ACTION_DIM), "std": torch.ones(ACTION_DIM) * 0.1})
    return policy


def count_env(policy, max_steps=(7, 11)):
    """Two counting-task envs that truncate at different steps, so rows reset at different times."""
    factories = [
        functools.partial(TaskEnvFactory("count", {"max_steps": m, "image_size": 32}))
        for m in max_steps
    ]
    env = TransformedEnv(SerialEnv(len(factories), factories), InitTracker())
    env.append_transform(policy.make_tensordict_primer())
    env.set_seed(0)
    return env


def test_collector_rollout_replans_every_k_steps_and_memory_advances_every_step():
    policy = tiny_policy(execute=3)
    calls = []
    original = policy.decoder.sample
    policy.decoder.sample = lambda z, *a, **k: calls.append(z.shape[0]) or original(z, *a, **k)
    env = count_env(policy)
    collector = Collector(env, policy, frames_per_batch=2 * 24, total_frames=-1)
    calls.clear()  # the collector's set-up call on a reset tensordict
    policy.queue.decoder_calls = 0
    batch = next(iter(collector)).clone()
    collector.shutdown()

    is_init = batch["is_init"].squeeze(-1)
    assert is_init[:, 1:].any() and not (is_init[0] == is_init[1]).all()
    # steps since the episode start; replanning exactly at multiples of k = 3
    since = torch.zeros_like(is_init, dtype=torch.long)
    for t in range(1, is_init.shape[1]):
        since[:, t] = torch.where(is_init[:, t], 0, since[:, t - 1] + 1)
    replanned = batch["recat", "queue", "replanned"]
    assert torch.equal(replanned, since % 3 == 0)
    # the decoder runs once per step with a replanning row, on those rows only
    assert calls == replanned.sum(0)[replanned.any(0)].tolist()
    assert policy.queue.decoder_calls == len(calls)
    # the emitted action is the chunk's entry at the queue position
    pos = since % 3
    chunk = batch[keys.ACTION_CHUNK]
    torch.testing.assert_close(
        batch[keys.ACTION],
        chunk.gather(2, pos[..., None, None].expand(-1, -1, 1, ACTION_DIM)).squeeze(2),
    )
    # memory advances at every step, also while a chunk executes
    assert (batch[("next", *MEMORY_KEY)] != batch[MEMORY_KEY]).flatten(2).any(-1).all()
    # and the collected memory readouts are what one recurrent pass over the batch gives
    inputs = batch.select(*policy.encoder.in_keys, "is_init", *policy.memory.state_keys()).clone()
    with set_recurrent_mode(True), torch.no_grad():
        policy.encoder(inputs)
        policy.memory(inputs)
    torch.testing.assert_close(inputs[keys.M], batch[keys.M], atol=1e-4, rtol=1e-4)


def test_rollouts_are_reproducible_under_a_seed():
    policy = tiny_policy()
    env = count_env(policy, max_steps=(9, 9))

    def rollout(seed):
        policy.seed(seed)
        env.set_seed(0)
        with torch.no_grad():
            return env.rollout(9, policy)[keys.ACTION]

    a, b, c = rollout(0), rollout(0), rollout(1)
    assert torch.equal(a, b) and not torch.allclose(a, c)


def synthetic_episodes(B=4, T=12, generator=None):
    g = generator or torch.Generator().manual_seed(0)
    instructions = ["two scoops", "three scoops", "two scoops", "place the cube"][:B]
    td = TensorDict(
        {
            ("observation", "image", "side"): torch.randint(
                0, 256, (B, T, 3, 32, 32), dtype=torch.uint8, generator=g
            ),
            ("observation", "image", "wrist"): torch.randint(
                0, 256, (B, T, 3, 32, 32), dtype=torch.uint8, generator=g
            ),
            ("observation", "state"): torch.randn(B, T, STATE_DIM, generator=g),
            "action": 0.1 * torch.randn(B, T, ACTION_DIM, generator=g),
            "is_init": torch.zeros(B, T, 1, dtype=torch.bool),
        },
        batch_size=[B, T],
    )
    td["is_init"][:, 0] = True
    td["is_init"][1, T // 2] = True  # a second episode inside row 1
    td["language_instruction"] = NonTensorStack.from_list([[text] * T for text in instructions])
    return td


def test_loss_overfits_four_short_episodes():
    """Flow matching memorises 4 short episodes (smooth per-episode action ramps): the loss
    falls at least tenfold (here 1.96 to 0.12; another CPU's float rounding gave 0.155)."""
    policy = tiny_policy(decoder_steps=None).train()
    B, T = 4, 8
    batch = synthetic_episodes(B, T)
    g = torch.Generator().manual_seed(1)
    offsets = 0.1 * torch.randn(B, 1, ACTION_DIM, generator=g)
    batch["action"] = offsets + 0.01 * torch.arange(T, dtype=torch.float32).view(1, T, 1)
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    first = policy.loss(batch, generator=g).item()
    for _ in range(150):
        loss = policy.loss(batch, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        final = sum(policy.loss(batch, generator=g).item() for _ in range(8)) / 8
    assert first > 1.0 and final < 0.1 * first, (first, final)


@pytest.mark.parametrize("conditioning", CONDITIONINGS)
def test_every_conditioning_variant_trains_and_rolls_out(conditioning):
    policy = tiny_policy(conditioning, memory=conditioning != "none").train()
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in policy.decoder.parameters()]
    loss = policy.loss(synthetic_episodes(B=2, T=6))
    loss.backward()
    opt.step()
    assert torch.isfinite(loss)
    assert any(
        not torch.equal(b, p) for b, p in zip(before, policy.decoder.parameters(), strict=True)
    )
    env = count_env(policy, max_steps=(4,))
    with torch.no_grad():
        out = env.rollout(5, policy, break_when_any_done=False)
    assert out[keys.ACTION].shape == (1, 5, ACTION_DIM) and torch.isfinite(out[keys.ACTION]).all()


def test_chunk_targets_pad_past_episode_end():
    actions = torch.arange(6.0).view(1, 6, 1)
    is_init = torch.tensor([[True, False, False, False, True, False]])
    chunks, pad = chunk_targets(actions, is_init, horizon=3)
    assert pad[0, 2].tolist() == [False, False, True]  # step 4 is the next episode
    assert pad[0, 5].tolist() == [False, True, True]  # past the row's end
    assert chunks[0, 4, :2, 0].tolist() == [4.0, 5.0]


def test_presets_build_and_report_parameters():
    small = ReCATPolicy.from_preset("small", action_dim=8, cameras=CAMS, state_dim=8)
    total, trainable = small.num_parameters()
    assert total == trainable > 1e6 and "ReCATPolicy" in small.summary()
    with torch.device("meta"):
        paper = ReCATPolicy.from_preset("paper", action_dim=8, cameras=CAMS, state_dim=8)
    assert paper.memory.mixer.d_model == 768 and paper.decoder.horizon == 16
    assert paper.queue.execute == 4 and paper.queue.num_steps == 4
    assert paper.num_parameters()[0] > 100e6
    memoryless = ReCATPolicy.from_preset("small", memory=MemoryConfig(kind="none"))
    assert memoryless.memory is None and memoryless.decoder.conditioning == "none"


def test_bad_input_is_a_clear_error():
    policy = tiny_policy()
    with pytest.raises(ValueError, match="action_dim=8"):
        policy.set_normalization({"mean": torch.zeros(3), "std": torch.ones(3)})
    dec = policy.decoder
    with pytest.raises(ValueError, match="execute: expected 1 <= k <= K=8"):
        ReCATPolicy(policy.encoder, policy.memory, dec, execute=9)
    with pytest.raises(ValueError, match="num_steps: expected N >= 1"):
        ReCATPolicy(policy.encoder, policy.memory, dec, num_steps=0)
    unfitted = ReCATPolicy(policy.encoder, policy.memory, dec)
    env = count_env(unfitted, max_steps=(3,))
    with pytest.raises(ValueError, match="statistics missing at inference"):
        env.rollout(2, unfitted)
    with pytest.raises(ValueError, match=r"'action': expected shape \[2, 6, 8\]"):
        policy.loss(
            synthetic_episodes(B=2, T=6).exclude("action").set("action", torch.zeros(2, 6, 3))
        )
