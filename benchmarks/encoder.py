"""Benchmark of the observation encoder on CPU: frames/s and parameter counts.

* frames/s of the ``small`` preset (2 cameras 64x64, state_dim 8) in eval / inference mode at
  batch 1 and 32, median over repeats, with the instruction features cached (the rollout case:
  one instruction per episode) and with the cache off (``text_cache_size=0``);
* frames/s of one training step (forward + backward, train mode) of ``small`` at batch 32;
* frames/s of the ``paper`` preset at batch 1 (built-in backbones at width 768);
* parameter counts (total / trainable, and per part) of both presets with the built-in
  backbones (pretrained backbones need weights on disk and are not counted here).

Writes ``benchmarks/results/encoder.json`` and prints a table.

    python benchmarks/encoder.py                 # 1 and 2 threads, a few minutes on 2 cores
    python benchmarks/encoder.py --threads 2 --repeats 3

On a machine shared with other jobs, 2 threads can collapse (an OpenMP barrier waits for a
descheduled thread); the 1-thread rows and the recorded load average show whether that happened.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from tensordict import TensorDict

from _common import write_results
from recat_rl import keys
from recat_rl.modules.encoder import ObservationEncoder

CAMERAS = ("side", "wrist")
STATE_DIM = 8
INSTRUCTION = "scoop the soil exactly three times, then water the flower"
PARTS = ("vision", "text", "compressor", "frame_encoder")


def frames(batch: int, size: int) -> TensorDict:
    td = TensorDict({keys.STATE: torch.randn(batch, STATE_DIM)}, batch_size=[batch])
    for cam in CAMERAS:
        td.set(keys.image(cam), torch.randint(0, 256, (batch, 3, size, size), dtype=torch.uint8))
    td.set(keys.INSTRUCTION, INSTRUCTION)
    return td


def counts(enc: ObservationEncoder) -> dict:
    total, trainable = enc.num_parameters()
    parts = {p: sum(x.numel() for x in getattr(enc, p).parameters()) for p in PARTS}
    parts["other"] = total - sum(parts.values())
    return {"total": total, "trainable": trainable, "parts": parts}


def inference(enc: ObservationEncoder, batch: int):
    td = frames(batch, enc.image_size)

    def run():
        with torch.inference_mode():
            enc(td)

    return run


def train_step(enc: ObservationEncoder, batch: int):
    td = frames(batch, enc.image_size)

    def run():
        enc.zero_grad(set_to_none=True)
        enc(td)[keys.Z].square().mean().backward()

    return run


def median_times(cases: list, repeats: int, warmup: int = 3) -> list[float]:
    """Median wall time of each case's ``run()``. After ``warmup`` untimed calls of each (the
    first calls of a shape pay for oneDNN primitives and allocator growth), the cases are timed
    round-robin, one call each per round, so that a change of machine load hits all alike."""
    for case in cases:
        for _ in range(warmup):
            case["run"]()
    times: list[list[float]] = [[] for _ in cases]
    for _ in range(repeats):
        for case, ts in zip(cases, times, strict=True):
            t0 = time.perf_counter()
            case["run"]()
            ts.append(time.perf_counter() - t0)
    return [statistics.median(ts) for ts in times]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument(
        "--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to time"
    )
    args = parser.parse_args()
    torch.manual_seed(0)
    load_before = os.getloadavg()

    small = ObservationEncoder.from_preset("small", cameras=CAMERAS, state_dim=STATE_DIM).eval()
    uncached = ObservationEncoder.from_preset(
        "small", cameras=CAMERAS, state_dim=STATE_DIM, text_cache_size=0
    ).eval()
    training = ObservationEncoder.from_preset("small", cameras=CAMERAS, state_dim=STATE_DIM)
    paper = ObservationEncoder.from_preset("paper", cameras=CAMERAS, state_dim=STATE_DIM).eval()
    cases = [
        {"preset": "small", "mode": "inference", "batch": 1, "run": inference(small, 1)},
        {"preset": "small", "mode": "inference", "batch": 32, "run": inference(small, 32)},
        {"preset": "small, no text cache", "mode": "inference", "batch": 1,
         "run": inference(uncached, 1)},
        {"preset": "small, no text cache", "mode": "inference", "batch": 32,
         "run": inference(uncached, 32)},
        {"preset": "small", "mode": "train step", "batch": 32, "run": train_step(training, 32)},
        {"preset": "paper", "mode": "inference", "batch": 1, "run": inference(paper, 1)},
    ]  # fmt: skip

    rows = []
    for threads in args.threads:
        torch.set_num_threads(threads)
        for case, t in zip(cases, median_times(cases, args.repeats), strict=True):
            row = {k: v for k, v in case.items() if k != "run"}
            rows.append({**row, "threads": threads, "frames_per_s": case["batch"] / t})
            print(
                f"{case['preset']:<22}{case['mode']:<12}{case['batch']:>6}{threads:>8}"
                f"{case['batch'] / t:>14.1f}",
                flush=True,
            )

    params = {"small": counts(small), "paper": counts(paper)}
    for name, c in params.items():
        parts = "  ".join(f"{k}={v / 1e6:.2f}M" for k, v in c["parts"].items())
        print(f"{name:<8} total={c['total']:,} trainable={c['trainable']:,}  {parts}")
    path = write_results(
        "encoder",
        {
            "cameras": list(CAMERAS),
            "state_dim": STATE_DIM,
            "instruction": INSTRUCTION,
            "repeats": args.repeats,
            "timing": "median wall time over repeats (round-robin over cases) after 3 warm-up calls",
            "load_average_1_5_15min": {"before": load_before, "after": os.getloadavg()},
            "throughput": rows,
            "parameters": params,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    print(f"{'preset':<22}{'mode':<12}{'batch':>6}{'threads':>8}{'frames/s':>14}")
    main()
