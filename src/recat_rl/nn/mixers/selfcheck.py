"""Run every memory update rule on random data: chunked-vs-step agreement and timing.

This is ``recat-rl rules``: a one-minute check that the kernels on this machine agree with
their recurrent definition and how fast they are, and which kernel backend each rule runs on
(:mod:`recat_rl.ops.backends`: ``torch``, ``fla``, ``mamba_ssm``; ``--device cuda`` to check the
GPU's). Each rule is built with its class's example options at ``--d-model``
(:meth:`~recat_rl.nn.mixers.base.Mixer.example_options_at`; at the default 256: Mamba heads of
64 with 64 states, 4 delta-rule heads, 8 attention heads over a 4096-step cache). The full
measurement is ``benchmarks/memory_rules.py``.

Examples:
    >>> r = check_rule("mamba2", d_model=32, T=20, options=dict(d_state=16, head_dim=16))
    >>> r["rel_rms"] < 1e-4
    True
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import torch
import tyro

from recat_rl.nn import MIXERS, build_mixer, count_parameters, mixer_class
from recat_rl.nn.mixers.base import Mixer
from recat_rl.ops.backends import backend_report


def median_time(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` in seconds over ``repeats`` runs (after one warm-up)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def step_loop(mixer: Mixer, x: torch.Tensor) -> torch.Tensor:
    state = mixer.init_state(x.shape[0], device=x.device)
    ys = []
    for t in range(x.shape[1]):
        y, state = mixer.step(x[:, t], state)
        ys.append(y)
    return torch.stack(ys, 1)


def rule_backends(device: str | torch.device = "cpu") -> dict[str, str]:
    """The kernel backend of every rule in :data:`MIXERS` on ``device`` (``"torch"`` for the
    rules without a kernel seam: LSTM / GRU).

    Examples:
        >>> rule_backends()["mamba3"]
        'torch'
    """
    report = backend_report(device)
    return {rule: report.get(rule, "torch") for rule in MIXERS}


@torch.inference_mode()
def check_rule(
    rule: str, d_model: int, T: int, options: dict, repeats: int = 1, device: str = "cpu"
) -> dict:
    """Agreement (relative RMS) and median timing of chunked forward vs the step loop."""
    mixer = build_mixer(rule, d_model, **options).to(device).eval()
    x = torch.randn(1, T, d_model, device=device)
    y = mixer(x)[0]
    y_loop = step_loop(mixer, x)
    err = float((y - y_loop).norm() / y_loop.norm().clamp_min(1e-12))
    chunked = median_time(lambda: mixer(x), repeats)
    loop = median_time(lambda: step_loop(mixer, x), repeats)
    return dict(
        rule=rule,
        backend=rule_backends(device)[rule],
        params=count_parameters(mixer),
        T=T,
        rel_rms=err,
        chunked_s=chunked,
        loop_s=loop,
        speedup=loop / chunked,
    )


@dataclasses.dataclass
class RulesConfig:
    """Check every update rule on random data."""

    d_model: int = 256
    """model width (each rule takes its class's ``example_options_at(d_model)``)"""
    T: int = 512
    """sequence length"""
    threads: int = 2
    """torch CPU threads"""
    device: str = "cpu"
    """where the rules run (``cuda`` to check the fast kernels)"""


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(RulesConfig, args=argv, prog="recat-rl rules")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(0)
    print(
        f"{'rule':<16}{'backend':<11}{'params':>10}{'rel_rms':>11}{'chunked ms':>12}"
        f"{'loop ms':>10}{'speedup':>9}"
    )
    ok = True
    for rule in MIXERS:
        options = mixer_class(rule).example_options_at(cfg.d_model)
        r = check_rule(rule, cfg.d_model, cfg.T, options, device=cfg.device)
        ok &= r["rel_rms"] <= 2e-3
        print(
            f"{rule:<16}{r['backend']:<11}{r['params']:>10,}{r['rel_rms']:>11.2e}"
            f"{r['chunked_s'] * 1e3:>12.1f}{r['loop_s'] * 1e3:>10.1f}{r['speedup']:>8.1f}x"
        )
    print("all rules agree (rel. RMS <= 2e-3)" if ok else "DISAGREEMENT above 2e-3")
    return 0 if ok else 1
