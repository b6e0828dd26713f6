"""bf16 autocast in training (``TrainConfig.amp``): one step of a tiny ReCAT policy on CPU.

Under ``amp="bf16"`` the trainer runs the loss under ``torch.autocast(device, bfloat16)``: the
matmuls read bf16 copies of their inputs, the parameters (and so the optimizer and the
checkpoints) stay float32, and the memory rules keep their state in float32
(:mod:`recat_rl.ops.precision`).
"""

from __future__ import annotations

import pytest
import torch
import tyro
from tensordict import TensorDict

from recat_rl.modules.policy import ReCATPolicy
from recat_rl.nn import build_mixer
from recat_rl.training import TrainConfig, Trainer
from recat_rl.training.cli import preset_default
from recat_rl.training.imitation import ImitationConfig
from recat_rl.training.loss import ReCATLoss

B, T, STATE, ACTION = 4, 12, 3, 2


def episodes(step: int, gen: torch.Generator) -> TensorDict:
    batch = TensorDict(
        {
            ("observation", "state"): torch.randn(B, T, STATE, generator=gen),
            "action": torch.randn(B, T, ACTION, generator=gen),
            "is_init": torch.zeros(B, T, 1, dtype=torch.bool),
            "language_instruction": "count",
        },
        [B, T],
    )
    batch["is_init"][:, 0] = True
    return batch


def one_step(tmp_path, amp: str) -> tuple[float, ReCATPolicy]:
    torch.manual_seed(0)
    policy = ReCATPolicy.from_preset("tiny", action_dim=ACTION, cameras=(), state_dim=STATE)
    policy.set_normalization({"mean": torch.zeros(ACTION), "std": torch.ones(ACTION)})
    cfg = TrainConfig(
        steps=1, warmup_steps=0, log_every=1, checkpoint_every=1, ema_decay=0.0,
        out_dir=str(tmp_path / amp), device="cpu", amp=amp, logger="none",
    )  # fmt: skip
    summary = Trainer(policy, ReCATLoss(policy), episodes, cfg).fit()
    return summary["loss"], policy


def test_bf16_step_on_cpu_is_close_to_float32_and_keeps_float32_parameters(tmp_path):
    """Same seed, same batch, same draws: the bf16 loss is finite, differs from the float32 one
    (autocast really ran) and lies within 1e-3 relative of it. bf16 keeps 8 significant bits
    (relative rounding 2^-9 ~ 2e-3 per operand); at initialisation the loss is dominated by its
    target ``a - eps``, which is exact in both runs, so the gap is far smaller (1.4e-5 measured);
    1e-3 leaves that margin and still catches a wrong-dtype or float16-range failure."""
    loss32, _ = one_step(tmp_path, "off")
    loss16, policy = one_step(tmp_path, "bf16")
    assert torch.isfinite(torch.tensor(loss16))
    assert loss16 != loss32
    assert abs(loss16 - loss32) <= 1e-3 * abs(loss32), (loss16, loss32)
    assert all(p.dtype == torch.float32 for p in policy.parameters())


def test_memory_state_stays_float32_under_autocast():
    """Under CPU bf16 autocast a memory layer computes in bf16 and keeps its state in float32."""
    torch.manual_seed(0)
    mixer = build_mixer("mamba3", 32, d_state=16, head_dim=8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y, state = mixer(torch.randn(2, 7, 32))
    assert y.dtype == torch.bfloat16
    leaves = state.values(include_nested=True, leaves_only=True)
    assert all(s.dtype == torch.float32 for s in leaves)


def test_cli_amp_option():
    """``recat-rl train --train.amp bf16`` reaches ``TrainConfig.amp``; an unknown value fails."""
    argv = ["--train.amp", "bf16"]
    config = tyro.cli(ImitationConfig, default=preset_default(argv), args=argv)
    assert config.train.amp == "bf16"
    with pytest.raises((SystemExit, ValueError)):
        tyro.cli(ImitationConfig, default=preset_default([]), args=["--train.amp", "fp16"])
