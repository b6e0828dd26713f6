"""The short causal convolution in front of the Mamba-2 and DeltaNet scans: the sequence form
equals its definition (``y_t = b + sum_j w_j x_{t-j}``, inputs of another episode left out, the
carried inputs being episode 0's) and a loop of :meth:`ShortConv.step` with the state zeroed at
every reset, outputs, carried state and gradients."""

from __future__ import annotations

import pytest
import torch

from recat_rl.nn.mixers.conv import ShortConv


def definition(conv: ShortConv, x, state, reset):
    """A plain loop over rows, steps and lags."""
    B, T, C = x.shape
    K = conv.kernel_size
    inputs = torch.cat([state, x], dim=1)  # inputs[K - 1 + t] = x[t]
    episode = [[0] * (K - 1) + reset[b].long().cumsum(0).tolist() for b in range(B)]
    rows = []
    for b in range(B):
        steps = []
        for t in range(T):
            y = conv.bias.clone() if conv.bias is not None else x.new_zeros(C)
            for j in range(K):
                if episode[b][K - 1 + t - j] == episode[b][K - 1 + t]:
                    y = y + conv.weight[j] * inputs[b, K - 1 + t - j]
            steps.append(y)
        rows.append(torch.stack(steps))
    tail = [
        torch.stack([
            inputs[b, s] if episode[b][s] == episode[b][-1] else x.new_zeros(C)
            for s in range(T, T + K - 1)
        ]) if K > 1 else x.new_zeros(0, C)
        for b in range(B)
    ]  # fmt: skip
    return torch.stack(rows), torch.stack(tail)


@pytest.mark.parametrize("K", [1, 2, 4, 5])
@pytest.mark.parametrize("T", [1, 3, 4, 9])
@pytest.mark.parametrize("p_reset", [0.0, 0.3, 1.0])
@pytest.mark.parametrize("bias", [True, False])
def test_the_sequence_form_is_its_definition(K, T, p_reset, bias):
    torch.manual_seed(K * 100 + T)
    conv = ShortConv(5, K, bias=bias).double()
    if bias:
        torch.nn.init.normal_(conv.bias)
    x = torch.randn(3, T, 5, dtype=torch.float64, requires_grad=True)
    state = torch.randn(3, K - 1, 5, dtype=torch.float64)
    reset = torch.rand(3, T) < p_reset
    y, tail = conv(x, state, reset)
    y_ref, tail_ref = definition(conv, x, state, reset)
    torch.testing.assert_close(y, y_ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(tail, tail_ref, rtol=0, atol=0)
    weight = torch.randn_like(y)
    params = [x, *conv.parameters()]
    grads = torch.autograd.grad((y * weight).sum() + tail.sum(), params)
    grads_ref = torch.autograd.grad((y_ref * weight).sum() + tail_ref.sum(), params)
    for g, g_ref in zip(grads, grads_ref, strict=True):
        torch.testing.assert_close(g, g_ref, rtol=0, atol=1e-12)


def test_the_sequence_form_is_a_loop_of_steps_with_resets():
    torch.manual_seed(0)
    conv = ShortConv(7, 4).double()
    x = torch.randn(2, 40, 7, dtype=torch.float64)
    state = torch.randn(2, 3, 7, dtype=torch.float64)
    reset = torch.zeros(2, 40, dtype=torch.bool)
    reset[0, [0, 5, 6, 30]] = True  # a one-step episode among them
    reset[1, 17] = True  # row 1 starts inside the carried inputs' episode
    y, tail = conv(x, state, reset)
    s, steps = state.clone(), []
    for t in range(40):
        s = torch.where(reset[:, t, None, None], 0.0, s)
        out, s = conv.step(x[:, t], s)
        steps.append(out)
    torch.testing.assert_close(y, torch.stack(steps, 1), rtol=0, atol=1e-12)
    torch.testing.assert_close(tail, s, rtol=0, atol=1e-12)
