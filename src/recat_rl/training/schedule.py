"""Linear warmup then cosine decay to a floor, as a ``torch.optim.lr_scheduler.LambdaLR``.

With peak rate ``lr``, ``W`` warmup steps, ``S`` total steps and floor ratio ``r``, step
``n = 1, ..., S`` (the ``n``-th optimizer step) runs at ``lr * f(n)`` with

    f(n) = n / W                                        for n <= W
    f(n) = r + (1 - r) * (1 + cos(pi * (n - W) / (S - W))) / 2   for n > W

so the rate reaches ``lr`` at step ``W`` and ``lr * r`` at the last step ``S`` (and stays there
if the scheduler is stepped past ``S``). ``LambdaLR``
counts completed steps ``i = n - 1``. The factor is a plain function of the config, so it is
not stored in the scheduler's state dict: a resumed run rebuilds it from its own config.

Examples:
    >>> import torch
    >>> opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    >>> sched = warmup_cosine(opt, warmup_steps=2, total_steps=6, min_lr_ratio=0.1)
    >>> rates = []
    >>> for _ in range(6):
    ...     rates.append(round(sched.get_last_lr()[0], 4))
    ...     opt.step()
    ...     sched.step()
    >>> rates
    [0.5, 1.0, 0.8682, 0.55, 0.2318, 0.1]
"""

from __future__ import annotations

import math

from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR


def warmup_cosine(
    optimizer: Optimizer, *, warmup_steps: int, total_steps: int, min_lr_ratio: float
) -> LambdaLR:
    """The warmup + cosine ``LambdaLR`` of the module docstring on ``optimizer``."""
    if total_steps < 1:
        raise ValueError(f"total_steps: expected an integer >= 1, got {total_steps}")
    if not 0 <= warmup_steps <= total_steps:
        raise ValueError(
            f"warmup_steps: expected 0 <= warmup_steps <= {total_steps}, got {warmup_steps}"
        )
    if not 0 <= min_lr_ratio <= 1:
        raise ValueError(f"min_lr_ratio: expected a float in [0, 1], got {min_lr_ratio}")
    decay_steps = max(1, total_steps - warmup_steps)

    def factor(completed: int) -> float:
        n = completed + 1
        if n <= warmup_steps:
            return n / warmup_steps
        progress = min(1.0, (n - warmup_steps) / decay_steps)
        return min_lr_ratio + (1 - min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return LambdaLR(optimizer, factor)
