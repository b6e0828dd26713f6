"""Benchmark of the memory update rules on CPU: chunked scan vs step loop, and step latency.

For every rule at d_model=256 (parameters matched to Mamba-2's count):
* the chunked forward against a Python loop of ``step`` for T in {256, 1024, 4096};
* the latency of one ``step`` with t = 10, 1000 and 4000 steps already in the state (the SSM
  rules stay flat; attention grows with its KV cache).
Writes ``benchmarks/results/memory_rules.json`` and prints a table.

    python benchmarks/memory_rules.py            # full (about 10 minutes on 2 cores)
    python benchmarks/memory_rules.py --quick    # T up to 1024, fewer repeats
"""

from __future__ import annotations

import argparse

import torch

from _common import write_results
from recat_rl.nn import MIXERS, build_mixer, count_parameters
from recat_rl.nn.selfcheck import DEFAULT_OPTIONS, median_time, step_loop

D_MODEL = 256


@torch.inference_mode()
def step_latency_us(mixer, t: int, repeats: int) -> float:
    """Median latency of one step after ``t`` steps of history."""
    _, state = mixer(torch.randn(1, t, D_MODEL))
    x = torch.randn(1, D_MODEL)
    return median_time(lambda: mixer.step(x, state), repeats) * 1e6


@torch.inference_mode()
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="T up to 1024, fewer repeats")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    lengths = (256, 1024) if args.quick else (256, 1024, 4096)
    repeats = 3 if args.quick else 5

    budget = count_parameters(build_mixer("mamba2", D_MODEL, **DEFAULT_OPTIONS["mamba2"]))
    rows = []
    for rule in MIXERS:
        opts = dict(DEFAULT_OPTIONS[rule])
        mixer = build_mixer(rule, D_MODEL, param_budget=budget, **opts).eval()
        step_us = {t: step_latency_us(mixer, t, 50) for t in (10, 1000, 4000)}
        for T in lengths:
            x = torch.randn(1, T, D_MODEL)
            chunked = median_time(lambda x=x, m=mixer: m(x), repeats)
            loop = median_time(lambda x=x, m=mixer: step_loop(m, x), max(1, repeats // 2))
            rows.append(
                dict(
                    rule=rule,
                    params=count_parameters(mixer),
                    T=T,
                    chunked_s=chunked,
                    loop_s=loop,
                    speedup=loop / chunked,
                    step_us=step_us,
                )
            )
            r = rows[-1]
            print(
                f"{rule:<16}{r['params']:>10,}{T:>6}{chunked * 1e3:>11.1f}{loop * 1e3:>11.1f}"
                f"{r['speedup']:>8.1f}x  "
                + "  ".join(f"t={t}:{us:>7.0f}us" for t, us in step_us.items()),
                flush=True,
            )
    path = write_results(
        "memory_rules",
        {"d_model": D_MODEL, "param_budget": budget, "options": DEFAULT_OPTIONS, "rows": rows},
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    print(
        f"{'rule':<16}{'params':>10}{'T':>6}{'chunked ms':>11}{'loop ms':>11}{'speedup':>9}  step latency"
    )
    main()
