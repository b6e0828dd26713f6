"""DiffusionPolicy (the paper's DP and DP-H baselines): U-Net and FiLM, diffusers' DDPM loss and
DDIM sampling, training, parameter counts, rollouts in a TorchRL collector and the evaluation loop
on a PyBullet task, the short history's window, overfitting, bad input."""

from __future__ import annotations

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.collectors import Collector
from torchrl.modules import set_recurrent_mode

from recat_rl import keys
from recat_rl.baselines.diffusion_policy.decoder import DiffusionDecoder
from recat_rl.baselines.diffusion_policy.policy import DiffusionPolicy
from recat_rl.baselines.diffusion_policy.unet1d import ConditionalUnet1D
from recat_rl.envs import make_env
from recat_rl.evaluation.rollout import run_episodes
from recat_rl.modules.policy import chunk_targets
from recat_rl.nn.film import FiLM
from recat_rl.training.checkpoint import load_checkpoint
from recat_rl.training.config import TrainConfig
from recat_rl.training.trainer import Trainer

CAMS, STATE_DIM, ACTION_DIM = ("side", "wrist"), 8, 8
LOW, HIGH = -torch.ones(ACTION_DIM) * 0.5, torch.ones(ACTION_DIM) * 2.0


def tiny_policy(**kw) -> DiffusionPolicy:
    torch.manual_seed(0)
    policy = DiffusionPolicy.from_preset(
        "tiny", action_dim=ACTION_DIM, cameras=CAMS, state_dim=STATE_DIM, **kw
    )
    policy.set_normalization({"min": LOW, "max": HIGH})
    return policy


def episodes(B=2, T=10, seed=0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            **{
                keys.image(c): torch.randint(
                    0, 256, (B, T, 3, 32, 32), dtype=torch.uint8, generator=g
                )
                for c in CAMS
            },
            keys.STATE: torch.randn(B, T, STATE_DIM, generator=g),
            keys.ACTION: 0.5 + 0.3 * torch.randn(B, T, ACTION_DIM, generator=g),
            keys.IS_INIT: torch.zeros(B, T, 1, dtype=torch.bool),
        },
        batch_size=[B, T],
    )
    td[keys.IS_INIT][:, 0] = True
    td[keys.IS_INIT][1, T // 2] = True  # a second episode inside row 1
    return td


def test_unet_shapes_and_film_conditioning():
    torch.manual_seed(0)
    net = ConditionalUnet1D(action_dim=3, cond_dim=5, dims=(16, 32, 64), step_dim=8)
    x, s = torch.randn(2, 16, 3), torch.full((2,), 0.3)
    c1, c2 = torch.randn(2, 5), torch.randn(2, 5)
    y = net(x, s, c1)
    assert y.shape == (2, 16, 3)
    films = [m for m in net.modules() if isinstance(m, FiLM)]
    assert len(films) == 2 * (3 + 1 + 2)  # two per level down, middle, two per level up
    assert not torch.allclose(y, net(x, s, c2), atol=1e-4)
    assert not torch.allclose(y, net(x, torch.full((2,), 0.9), c1), atol=1e-4)
    # each row is conditioned on its own c only
    torch.testing.assert_close(net(x[:1], s[:1], c1[:1]), y[:1], atol=1e-5, rtol=1e-5)
    # the condition acts only through FiLM: identity FiLMs make the output ignore it
    for film in films:
        torch.nn.init.zeros_(film.proj.weight)
        torch.nn.init.zeros_(film.proj.bias)
    assert torch.equal(net(x, s, c1), net(x, s, c2))
    with pytest.raises(ValueError, match="multiple of 4"):
        net(torch.randn(2, 10, 3), s, c1)
    with pytest.raises(ValueError, match=r"cond: expected shape \[B=2, cond_dim=5\]"):
        net(x, s, torch.randn(2, 4))


def test_ddim_sampling_is_deterministic_under_a_generator():
    torch.manual_seed(0)
    dec = DiffusionDecoder.from_preset("tiny", action_dim=2, cond_dim=6)
    z = torch.randn(3, 6)

    def sample(seed, steps=10):
        return dec.sample(z, num_steps=steps, generator=torch.Generator().manual_seed(seed))

    a, b, c = sample(0), sample(0), sample(1)
    assert a.shape == (3, 16, 2) and torch.equal(a, b) and not torch.allclose(a, c)
    # diffusers' DDIM over 10 of the 100 training steps, from noisy to clean
    assert dec.sample_scheduler.timesteps.tolist() == list(range(90, -1, -10))
    assert sample(0, steps=4).shape == (3, 16, 2) and len(dec.sample_scheduler.timesteps) == 4


def test_ddpm_loss_is_the_epsilon_mse_of_diffusers_add_noise_and_ignores_padding():
    torch.manual_seed(0)
    dec = DiffusionDecoder.from_preset("tiny", action_dim=2, cond_dim=6)
    actions, z = torch.randn(4, 16, 2), torch.randn(4, 6)
    loss = dec.loss(actions, z, generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)  # the documented draw order: noise, then steps
    noise = torch.randn(actions.shape, generator=g)
    t = torch.randint(100, (4,), generator=g)
    abar = dec.train_scheduler.alphas_cumprod[t].view(4, 1, 1)
    noisy = abar.sqrt() * actions + (1 - abar).sqrt() * noise
    expected = (dec.unet(noisy, t.float() / 100, z) - noise).pow(2).mean()
    torch.testing.assert_close(loss, expected)
    # padded steps (even NaN) neither reach the loss nor its gradient
    pad = torch.zeros(4, 16, dtype=torch.bool)
    pad[:, 10:] = True
    bad = actions.clone()
    bad[:, 10:] = float("nan")
    masked = dec.loss(bad, z, pad_mask=pad, generator=torch.Generator().manual_seed(3))
    masked.backward()
    assert torch.isfinite(masked)
    assert all(torch.isfinite(p.grad).all() for p in dec.parameters() if p.grad is not None)


def test_policy_trains_one_step_and_gradients_reach_every_part():
    policy = tiny_policy(decoder_steps=4).train()
    batch = episodes()
    assert keys.INSTRUCTION not in policy.encoder.in_keys  # DP is not language-conditioned
    loss = policy.loss(batch, generator=torch.Generator().manual_seed(0))
    assert loss.ndim == 0 and torch.isfinite(loss) and loss > 0
    loss.backward()
    for part in (*policy.encoder.vision, policy.encoder.proprio, policy.decoder.unet):
        grads = [p.grad for p in part.parameters()]
        assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)
    before = [p.detach().clone() for p in policy.parameters()]
    torch.optim.AdamW(policy.parameters(), lr=1e-3).step()
    changed = [not torch.equal(b, p) for b, p in zip(before, policy.parameters(), strict=True)]
    assert all(changed)
    # a chunk is conditioned on its own frame only: a frame at an unsampled step cannot matter
    g = torch.Generator().manual_seed(5)
    steps = torch.rand(2, 10, generator=g).topk(4, dim=1).indices
    unused = sorted(set(range(10)) - set(steps[0].tolist()))[0]
    other = batch.clone()
    other[keys.image("side")][0, unused] = 0
    with torch.no_grad():
        a = policy.loss(batch, generator=torch.Generator().manual_seed(5))
        b = policy.loss(other, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)


def test_parameter_counts_are_what_the_policy_claims():
    policy = tiny_policy()
    total, trainable = policy.num_parameters()
    assert total == trainable == sum(p.numel() for p in policy.parameters()) == 1_669_304
    assert f"{total / 1e6:.2f}M params" in policy.summary()
    assert sum(p.numel() for p in policy.encoder.parameters()) == 351_920
    assert policy.decoder.num_parameters()[0] == 1_317_384
    with torch.device("meta"):
        paper = DiffusionPolicy.from_preset("paper", action_dim=8, cameras=CAMS, state_dim=8)
    assert paper.num_parameters()[0] == 104_748_808
    assert paper.encoder.out_dim == 2 * 512 + 64 and paper.decoder.unet.dims == (256, 512, 1024)
    assert paper.queue.execute == 8 and paper.queue.num_steps == 10
    with torch.device("meta"):
        paper_h = DiffusionPolicy.from_preset(
            "paper", action_dim=8, cameras=CAMS, state_dim=8, history=True
        )
    assert paper_h.num_parameters()[0] == 213_931_784
    assert paper_h.decoder.cond_dim == 8 * paper_h.encoder.out_dim
    assert tiny_policy(history=True).num_parameters()[0] == 3_475_640


@pytest.mark.parametrize("history", [None, {"window": 3, "stride": 2}])
def test_collector_rollout_replans_every_k_steps_within_the_action_range(history):
    policy = tiny_policy(execute=4, history=history).eval()
    env = make_env("count", num_envs=1, image_size=32, max_steps=20)
    env.append_transform(policy.make_tensordict_primer())
    env.set_seed(0)
    collector = Collector(env, policy, frames_per_batch=24, total_frames=-1)
    batch = next(iter(collector)).clone()
    collector.shutdown()
    is_init = batch[keys.IS_INIT].squeeze(-1)
    assert is_init[0] and is_init[20]  # the episode ends at 20 steps and restarts
    since = torch.zeros(24, dtype=torch.long)
    for t in range(1, 24):
        since[t] = 0 if is_init[t] else since[t - 1] + 1
    assert torch.equal(batch["recat", "queue", "replanned"], since % 4 == 0)
    action, chunk = batch[keys.ACTION], batch[keys.ACTION_CHUNK]
    torch.testing.assert_close(action, chunk[torch.arange(24), since % 4])
    # DDIM clips the clean chunk to [-1, 1], i.e. to [min, max] once un-normalized
    assert (action >= LOW - 1e-5).all() and (action <= HIGH + 1e-5).all()
    assert torch.isfinite(batch[keys.Z]).all() and batch[keys.Z].shape == (24, 144)
    if history is not None:  # the windows seen step by step are those of one recurrent pass
        window = batch[keys.HISTORY_FEATURES]
        assert window.shape == (24, 3, 144) and not window[:2, :2].any()  # before step 0
        z = batch[keys.Z]
        assert not window[2, 0].any() and torch.equal(window[2, 1], z[0])
        assert torch.equal(window[7], z[[3, 5, 7]]) and torch.equal(window[21, 2], z[21])
        assert not window[21, :2].any()  # the episode restarted at step 20
        inputs = batch.select(*policy.encoder.in_keys, keys.IS_INIT).unsqueeze(0)
        with set_recurrent_mode(True), torch.no_grad():
            policy.history(policy.encoder(inputs))
        torch.testing.assert_close(inputs[keys.HISTORY_FEATURES][0], window)


def test_evaluation_rollouts_take_the_policy_and_are_reproducible():
    policy = tiny_policy()
    opts = {"image_size": 32}
    a = run_episodes(policy, "count", episodes=1, num_envs=1, max_steps=6, env_options=opts)
    b = run_episodes(policy, "count", episodes=1, num_envs=1, max_steps=6, env_options=opts)
    assert a[0].length == 6 and (a[0].sparc, a[0].stages) == (b[0].sparc, b[0].stages)
    env = make_env("count", image_size=32, max_steps=9)
    env.append_transform(policy.make_tensordict_primer())

    def rollout(seed):
        policy.seed(seed)
        env.set_seed(0)
        with torch.no_grad():
            return env.rollout(9, policy)[keys.ACTION]

    x, y, z = rollout(0), rollout(0), rollout(1)
    assert torch.equal(x, y) and not torch.allclose(x, z)


def test_dph_action_sees_only_its_window():
    """DP-H with window 3, stride 2: the chunk sampled at step 7 depends on frames 3, 5, 7 only."""
    policy = tiny_policy(history={"window": 3, "stride": 2}).eval()
    base = episodes(B=2, T=8, seed=2)  # row 0: one episode

    def chunk_at_7(step=None):
        td = base.clone()
        if step is not None:
            td[keys.image("side")][0, step] = 255 - td[keys.image("side")][0, step]
        td = td.select(*policy.encoder.in_keys, keys.IS_INIT)
        with set_recurrent_mode(True), torch.no_grad():
            policy.history(policy.encoder(td))
        z = td[keys.HISTORY_FEATURES][:1, 7]
        return policy.decoder.sample(z, generator=torch.Generator().manual_seed(0))

    ref = chunk_at_7()
    for outside in (0, 1, 2, 4, 6):
        assert torch.equal(chunk_at_7(outside), ref), outside
    for inside in (3, 5, 7):
        assert not torch.allclose(chunk_at_7(inside), ref), inside


def test_dph_trains_one_step_through_the_window():
    policy = tiny_policy(history={"window": 3, "stride": 2}, decoder_steps=None).train()
    batch = episodes(B=2, T=8)
    loss = policy.loss(batch, generator=torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is not None for p in policy.parameters())
    # the last frame's image reaches the loss only through the chunk of step 7 (K=16 pads the
    # rest); frame 5 also reaches it through the windows of steps 5 and 7
    with torch.no_grad():
        a = policy.loss(batch, generator=torch.Generator().manual_seed(0))
        other = batch.clone()
        other[keys.image("side")][0, 5] = 0
        b = policy.loss(other, generator=torch.Generator().manual_seed(0))
    assert not torch.equal(a, b)


def test_trainer_fits_dph_and_its_checkpoint_rebuilds_the_policy(tmp_path):
    policy = tiny_policy(history={"window": 2, "stride": 3}, decoder_steps=4)
    cfg = TrainConfig(steps=2, warmup_steps=1, out_dir=str(tmp_path), device="cpu", log_every=1)
    summary = Trainer(policy, policy.loss, lambda step, g: episodes(seed=step), cfg).fit()
    assert summary["step"] == 2 and torch.isfinite(torch.tensor(summary["loss"]))
    ckpt = load_checkpoint(tmp_path)
    fresh = DiffusionPolicy.from_preset(
        "tiny", action_dim=8, cameras=CAMS, state_dim=8, history={"window": 2, "stride": 3}
    )
    fresh.load_state_dict(ckpt.state_dict)
    assert fresh.normalizer.fitted and torch.equal(fresh.normalizer.max, HIGH)
    z = torch.randn(2, 2, 144)
    sample = [
        p.decoder.sample(z, generator=torch.Generator().manual_seed(0)) for p in (policy, fresh)
    ]
    torch.testing.assert_close(sample[0], sample[1])


def test_dph_loss_encodes_only_what_the_windows_read_and_equals_encoding_every_frame():
    policy = tiny_policy(history={"window": 3, "stride": 2}, decoder_steps=3)
    batch = episodes(B=2, T=12, seed=4)
    loss = policy.loss(batch, generator=torch.Generator().manual_seed(7))
    # reference: every frame encoded, the same draws (step scores, noise, diffusion steps)
    g = torch.Generator().manual_seed(7)
    steps = torch.rand(2, 12, generator=g).topk(3, dim=1).indices
    td = batch.select(*policy.encoder.in_keys, keys.IS_INIT)
    with set_recurrent_mode(True):
        policy.history(policy.encoder(td))
    rows = torch.arange(2).unsqueeze(-1)
    chunks, pad = chunk_targets(batch[keys.ACTION], batch[keys.IS_INIT].squeeze(-1), 16)
    expected = policy.decoder.loss(
        policy.normalizer.normalize(chunks[rows, steps].flatten(0, 1)),
        td[keys.HISTORY_FEATURES][rows, steps].flatten(0, 1),
        pad_mask=pad[rows, steps].flatten(0, 1),
        generator=g,
    )
    torch.testing.assert_close(loss, expected)
    frames = []
    original = policy.encoder.forward
    policy.encoder.forward = lambda td: frames.append(td.batch_size.numel()) or original(td)
    policy.loss(batch, generator=torch.Generator().manual_seed(7))
    assert frames == [
        len(
            {(b, max(t - lag, 0)) for b in range(2) for t in steps[b].tolist() for lag in (0, 2, 4)}
        )
    ]


def test_overfits_one_fixed_batch():
    policy = tiny_policy(decoder_steps=None).train()
    batch = episodes(B=2, T=6, seed=1)
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)

    def held_out() -> float:  # the same noise and steps before and after training
        with torch.no_grad():
            return policy.loss(batch, generator=torch.Generator().manual_seed(123)).item()

    first = held_out()
    g = torch.Generator().manual_seed(0)
    for _ in range(50):
        loss = policy.loss(batch, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert held_out() < 0.5 * first, (first, held_out())


def test_bad_input_is_a_clear_error():
    policy = tiny_policy()
    batch = episodes()
    with pytest.raises(ValueError, match=r"'action': expected shape \[2, 10, 8\]"):
        policy.loss(batch.exclude(keys.ACTION).set(keys.ACTION, torch.zeros(2, 10, 3)))
    wrong = batch.exclude(keys.image("wrist")).set(
        keys.image("wrist"), torch.zeros(2, 10, 3, 64, 64, dtype=torch.uint8)
    )
    with pytest.raises(ValueError, match=r"'wrist'\): expected a camera image of shape .*32, 32"):
        policy.loss(wrong)
    with pytest.raises(ValueError, match="state_dim=8"):
        policy.loss(batch.exclude(keys.STATE).set(keys.STATE, torch.zeros(2, 10, 3)))
    with pytest.raises(ValueError, match="action_dim=8"):
        policy.set_normalization({"min": torch.zeros(3), "max": torch.ones(3)})
    with pytest.raises(ValueError, match="mode 'mean_std' does not map actions into"):
        policy.set_normalization({"mean": LOW, "std": HIGH}, mode="mean_std")
    with pytest.raises(ValueError, match="no memory path"):
        policy.decoder.sample(torch.randn(1, 144), torch.randn(1, 144))
    with pytest.raises(ValueError, match="num_steps: expected an int in"):
        policy.decoder.sample(torch.randn(1, 144), num_steps=101)
    with pytest.raises(ValueError, match="horizon: expected a positive multiple of 4"):
        DiffusionDecoder.from_preset("tiny", action_dim=2, cond_dim=4, horizon=10)
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        DiffusionPolicy.from_preset("huge")
    with pytest.raises(ValueError, match="batch: expected a \\[B, T\\]"):
        policy.loss(batch[0])
    batch[keys.INSTRUCTION] = NonTensorStack.from_list([["go"] * 10] * 2)
    assert torch.isfinite(policy.loss(batch))  # an instruction is there but not read
