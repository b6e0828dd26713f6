"""Benchmark of the observation encoder on CPU: frames/s and parameter counts.

* frames/s of the ``small`` preset (2 cameras 64x64, state_dim 8) in eval / inference mode at
  batch 1 and 32, median over repeats, with the instruction features cached (the rollout case:
  one instruction per episode) and with the cache off (``text_cache_size=0``);
* frames/s of one training step (forward + backward, train mode) of ``small`` at batch 32;
* frames/s of the ``paper`` preset at batch 1 (built-in backbones at width 768);
* parameter counts (total / trainable, and per part) of both presets with the built-in
  backbones (pretrained backbones need weights on disk and are not counted here).

Writes ``benchmarks/results/encoder.json`` and prints a table.

    python benchmarks/encoder.py            # about a minute on 2 cores
    python benchmarks/encoder.py --repeats 3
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


def median_time(fn, repeats: int, warmup: int = 3) -> float:
    """Median wall time of ``fn()`` over ``repeats`` runs, after ``warmup`` untimed runs (the
    first calls of a new shape pay for oneDNN primitive creation and allocator growth)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def counts(enc: ObservationEncoder) -> dict:
    total, trainable = enc.num_parameters()
    parts = {p: sum(x.numel() for x in getattr(enc, p).parameters()) for p in PARTS}
    parts["other"] = total - sum(parts.values())
    return {"total": total, "trainable": trainable, "parts": parts}


def inference_fps(enc: ObservationEncoder, batch: int, repeats: int) -> float:
    td = frames(batch, enc.image_size)
    with torch.inference_mode():
        return batch / median_time(lambda: enc(td), repeats)


def train_fps(enc: ObservationEncoder, batch: int, repeats: int) -> float:
    td = frames(batch, enc.image_size)
    enc.train()

    def step():
        enc.zero_grad(set_to_none=True)
        enc(td)[keys.Z].square().mean().backward()

    fps = batch / median_time(step, repeats)
    enc.eval()
    return fps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    load_before = os.getloadavg()

    small = ObservationEncoder.from_preset("small", cameras=CAMERAS, state_dim=STATE_DIM).eval()
    uncached = ObservationEncoder.from_preset(
        "small", cameras=CAMERAS, state_dim=STATE_DIM, text_cache_size=0
    ).eval()
    paper = ObservationEncoder.from_preset("paper", cameras=CAMERAS, state_dim=STATE_DIM).eval()

    rows = []
    for name, enc, batch, mode in [
        ("small", small, 1, "inference"),
        ("small", small, 32, "inference"),
        ("small, no text cache", uncached, 1, "inference"),
        ("small, no text cache", uncached, 32, "inference"),
        ("small", small, 32, "train step"),
        ("paper", paper, 1, "inference"),
    ]:
        repeats = args.repeats if name != "paper" else max(3, args.repeats // 3)
        if mode == "train step":
            fps = train_fps(enc, batch, max(3, repeats // 2))
        else:
            fps = inference_fps(enc, batch, repeats)
        rows.append({"preset": name, "mode": mode, "batch": batch, "frames_per_s": fps})
        print(f"{name:<22}{mode:<12}{batch:>6}{fps:>14.1f}", flush=True)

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
            "timing": "median wall time over repeats after 3 warm-up calls, CPU",
            "load_average_1_5_15min": {"before": load_before, "after": os.getloadavg()},
            "throughput": rows,
            "parameters": params,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    print(f"{'preset':<22}{'mode':<12}{'batch':>6}{'frames/s':>14}")
    main()
