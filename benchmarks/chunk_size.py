"""Chunk size of the torch kernels: every rule's mixer, forward and backward, per chunk size.

The chunked scans split time into chunks of ``L`` steps: work inside a chunk is ``L x L`` per
head (the decayed attention of SSD, the triangular solve of the delta rules), work across chunks
is a loop of ``T / L`` steps. Which ``L`` is fastest depends on the machine and the shapes; this
measures it at the shapes the library runs on a CPU: a PPO minibatch (``[4, 128]``, the POPGym
benchmark's), the GAE pass over a whole batch (``[16, 128]``) and one long episode
(``[1, 1024]``), each rule built as ``make_memory_cell(rule, 128)`` builds it (the defaults a
user swapping cells gets). A time is the median of ``--repeats`` calls of forward + backward
(``y.square().sum().backward()``), the chunk sizes interleaved so that load hits them alike; one
thread. The chosen default is ``recat_rl.ops._checks.TORCH_CHUNK_SIZE``.

    python benchmarks/chunk_size.py                       # benchmarks/results/chunk_size.json
    python benchmarks/chunk_size.py --sizes 16,32,64,128 --repeats 21
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from _common import write_results
from recat_rl.modules import make_memory_cell
from recat_rl.ops._checks import TORCH_CHUNK_SIZE

RULES = ["mamba2", "mamba3", "gated_deltanet", "gated_deltanet2"]
SHAPES = {"ppo_minibatch": (4, 128), "gae_batch": (16, 128), "episode": (1, 1024)}


def fwd_bwd_ms(mixer, x: torch.Tensor, reset: torch.Tensor) -> float:
    start = time.perf_counter()
    y, _ = mixer(x, None, reset)
    y.square().sum().backward()
    return 1000 * (time.perf_counter() - start)


def measure(rule: str, shape: tuple[int, int], sizes: list[int], repeats: int) -> dict:
    """Median forward + backward milliseconds per chunk size, same weights and inputs."""
    torch.manual_seed(0)
    B, T = shape
    mixers = {c: make_memory_cell(rule, 128, chunk_size=c).mixer for c in sizes}
    first = mixers[sizes[0]]
    for m in mixers.values():
        m.load_state_dict(first.state_dict())
    x = torch.randn(B, T, 128, requires_grad=True)
    reset = torch.zeros(B, T, dtype=torch.bool)
    reset[:, 0] = True
    reset[-1, T // 3] = True  # one episode boundary inside a row
    times: dict[int, list[float]] = {c: [] for c in sizes}
    for c in sizes:  # warm-up
        fwd_bwd_ms(mixers[c], x, reset)
    for _ in range(repeats):
        for c in sizes:
            times[c].append(fwd_bwd_ms(mixers[c], x, reset))
    med = {c: statistics.median(v) for c, v in times.items()}
    best = min(med, key=med.get)
    return dict(
        rule=rule,
        shape=list(shape),
        median_ms={str(c): m for c, m in med.items()},
        fastest=best,
        default=TORCH_CHUNK_SIZE,
        default_vs_fastest=med[TORCH_CHUNK_SIZE] / med[best] if TORCH_CHUNK_SIZE in med else None,
        vs_64=(med[TORCH_CHUNK_SIZE] / med[64]) if {64, TORCH_CHUNK_SIZE} <= set(med) else None,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=lambda s: [int(v) for v in s.split(",")], default=[16, 32, 64])
    p.add_argument("--rules", type=lambda s: s.split(","), default=RULES)
    p.add_argument("--repeats", type=int, default=15)
    args = p.parse_args()
    if TORCH_CHUNK_SIZE not in args.sizes:
        p.error(f"--sizes: must include the default {TORCH_CHUNK_SIZE} to compare against it")
    torch.set_num_threads(1)
    rows = []
    print(f"{'rule':<17}{'shape':<11}" + "".join(f"{f'L={c} ms':>10}" for c in args.sizes))
    for name, shape in SHAPES.items():
        for rule in args.rules:
            row = dict(case=name, **measure(rule, shape, args.sizes, args.repeats))
            rows.append(row)
            print(
                f"{rule:<17}{shape!s:<11}"
                + "".join(f"{row['median_ms'][str(c)]:>10.2f}" for c in args.sizes)
                + f"   fastest L={row['fastest']}",
                flush=True,
            )
    path = write_results(
        "chunk_size",
        dict(
            command="python benchmarks/chunk_size.py " + " ".join(sys.argv[1:]),
            setting=dict(width=128, threads=1, repeats=args.repeats, timing="median ms, fwd+bwd"),
            default=TORCH_CHUNK_SIZE,
            rows=rows,
        ),
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
