"""``ChunkedPolicy.compile_step``: the compiled batch-1 step gives the eager step's actions.

On CPU only (``"default"`` mode); the CUDA-graph mode (``"reduce-overhead"``) is not run here:
no GPU. Compiling the tiny policy's step takes minutes on a small CPU, hence ``slow``.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.modules import set_recurrent_mode

from recat_rl import keys
from recat_rl.modules.action_queue import QUEUE_NOISE, REPLANNED
from recat_rl.modules.policy import ReCATPolicy

STATE, ACTION, STEPS = 3, 2, 6


def tiny_policy() -> ReCATPolicy:
    torch.manual_seed(0)
    policy = ReCATPolicy.from_preset("tiny", action_dim=ACTION, cameras=(), state_dim=STATE)
    policy.set_normalization({"mean": torch.zeros(ACTION), "std": torch.ones(ACTION)})
    return policy.eval()


def rollout(policy: ReCATPolicy, step) -> tuple[torch.Tensor, list[bool], TensorDict]:
    """``STEPS`` batch-1 steps of ``step`` from the primers' zero state, with fixed observations
    and chunk noise; the actions, which steps replanned, and the final state."""
    state = TensorDict({}, [])
    for primer in policy.make_tensordict_primer():
        state.update(primer.primers.zero())
    state = state.unsqueeze(0)
    g = torch.Generator().manual_seed(0)
    actions, replanned = [], []
    for t in range(STEPS):
        td = state.clone()
        td[keys.STATE] = torch.randn(1, STATE, generator=g)
        td[keys.IS_INIT] = torch.tensor([[t == 0]])
        td[QUEUE_NOISE] = torch.randn(1, policy.decoder.horizon, ACTION, generator=g)
        td.set(keys.INSTRUCTION, NonTensorStack("count"))
        with torch.no_grad(), set_recurrent_mode(False):
            out = step(td)
        actions.append(out[keys.ACTION])
        replanned.append(bool(out[REPLANNED].item()))
        state = out["next"].select(*state.keys(include_nested=True, leaves_only=True))
    return torch.cat(actions), replanned, state


@pytest.mark.slow
def test_compiled_step_gives_the_eager_actions():
    """Six steps (two chunks at the tiny preset's execute=4): the same actions and final state
    as eager, to float32 rounding (inductor fuses and reorders float ops: 1.2e-7 measured)."""
    policy = tiny_policy()
    eager = rollout(policy, policy)
    compiled = rollout(policy, policy.compile_step())
    assert eager[1] == compiled[1] and sum(eager[1]) >= 2  # it replanned at least twice
    torch.testing.assert_close(compiled[0], eager[0], rtol=1e-5, atol=1e-5)
    for key, value in eager[2].items(include_nested=True, leaves_only=True):
        torch.testing.assert_close(compiled[2][key], value, rtol=1e-5, atol=1e-5, msg=str(key))
