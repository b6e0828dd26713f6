"""Per-step inference latency of ``ReCATPolicy`` at batch 1: encoder, memory, decoder, rate, memory.

A rollout of S control steps on synthetic observations (uint8 images of the preset's size, a
fixed instruction, random proprioception), fed back as a TorchRL env would: the policy writes
its state to ``("next", key)``, the "env" writes the next observation under ``"next"`` and
:func:`torchrl.envs.utils.step_mdp` moves ``"next"`` to the root. The rollout starts from the
primer's zero state with ``is_init`` true at the first step only.

Each step calls the policy's parts in sequence (``policy.encoder``, ``policy.memory``,
``policy.queue``: the calls the sequential policy makes) and times each with
``time.perf_counter`` (CUDA synchronized around every part). The queue runs the decoder only
when its chunk is used up (every k-th step), so the decoder cost is reported per call (queue
time at the replanning steps) and amortized per step (per-call median / k). A second rollout
times ``policy(td)`` as one call and checks that it gives the same actions (same seeds).

Peak memory: the growth of the process's RSS high-water mark (``ru_maxrss``) while building the
policy and during the rollouts (a lower bound: an earlier, higher peak of the process hides it;
presets run from small to large), and ``torch.cuda.max_memory_allocated`` on CUDA.

Each preset is timed at every ``--threads`` count (2 and 1 by default). On a machine shared with
other jobs, 2 threads can collapse (an OpenMP barrier waits for a descheduled thread); the
1-thread rows and the recorded load average show whether that happened.

    python benchmarks/policy_latency.py                           # small S=64, paper S=8, CPU, 2 and 1 threads
    python benchmarks/policy_latency.py --presets small --steps 128 --threads 1
    python benchmarks/policy_latency.py --device cuda --steps 64 64
"""

from __future__ import annotations

import argparse
import itertools
import os
import resource
import statistics
import time

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import step_mdp

from _common import write_results
from recat_rl import keys
from recat_rl.modules import ReCATPolicy
from recat_rl.modules.action_queue import REPLANNED

CAMERAS = ("side", "wrist")
STATE_DIM = 8
ACTION_DIM = 8
INSTRUCTION = "scoop the soil exactly three times, then water the flower"
PAPER_REFERENCE = {
    "step_ms": 59.0,
    "rate_hz": 16.9,
    "device": "NVIDIA RTX 4060 Ti",
    "note": "the paper's policy with pretrained vision / text backbones (374M total, 142M "
    "trainable parameters); the presets here use the built-in backbones",
}


def observation(policy: ReCATPolicy, generator: torch.Generator, device: torch.device) -> dict:
    """One frame at batch 1: uint8 images of the encoder's size, random proprio, the instruction."""
    size = policy.encoder.image_size
    obs = {
        keys.image(cam): torch.randint(0, 256, (1, 3, size, size), dtype=torch.uint8,
                                       generator=generator).to(device)
        for cam in CAMERAS
    }  # fmt: skip
    obs[keys.STATE] = torch.randn(1, STATE_DIM, generator=generator).to(device)
    return obs


def first_step(policy: ReCATPolicy, generator: torch.Generator, device: torch.device) -> TensorDict:
    """The env's reset tensordict: the primers' zero state, the first frame, ``is_init`` true."""
    td = TensorDict(observation(policy, generator, device), batch_size=[1], device=device)
    for primer in policy.make_tensordict_primer():
        spec = primer.primers
        td.update(spec.expand(1, *spec.shape).zero().to(device))
    td.set(keys.INSTRUCTION, INSTRUCTION)
    td.set(keys.IS_INIT, torch.ones(1, 1, dtype=torch.bool, device=device))
    return td


def env_step(td: TensorDictBase, policy: ReCATPolicy, generator: torch.Generator) -> TensorDict:
    """Write the next frame under ``"next"`` (the policy put its next state there) and move it
    to the root, keeping nothing else, as ``EnvBase.rollout`` does between steps."""
    nxt = td.get("next")
    nxt.update(observation(policy, generator, td.device))
    nxt.set(keys.INSTRUCTION, INSTRUCTION)
    nxt.set(keys.IS_INIT, torch.zeros(1, 1, dtype=torch.bool, device=td.device))
    return step_mdp(td, keep_other=False)


def rollout(policy: ReCATPolicy, steps: int, seed: int, parts: bool) -> dict:
    """``steps`` control steps from a fresh episode; per-step times in ms and the actions."""
    device = next(policy.parameters()).device
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    policy.seed(seed)
    td = first_step(policy, generator, device)
    calls = (policy.encoder, policy.memory, policy.queue) if parts else (policy,)
    times: list[list[float]] = []
    replanned, actions = [], []
    for _ in range(steps):
        stamps = []
        sync()
        stamps.append(time.perf_counter())
        for call in calls:
            call(td)
            sync()
            stamps.append(time.perf_counter())
        times.append([1e3 * (b - a) for a, b in itertools.pairwise(stamps)])
        replanned.append(bool(td.get(REPLANNED).item()))
        actions.append(td.get(keys.ACTION).cpu())
        td = env_step(td, policy, generator)
    return {"times": times, "replanned": replanned, "actions": torch.cat(actions)}


def percentile(xs: list[float], q: float) -> float:
    """Linear-interpolated ``q``-quantile (``q`` in [0, 1]) of a non-empty list."""
    s = sorted(xs)
    pos = q * (len(s) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def summary(xs: list[float]) -> dict:
    return {"median_ms": statistics.median(xs), "p95_ms": percentile(xs, 0.95), "n": len(xs)}


def max_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def latency(policy: ReCATPolicy, steps: int, warmup: int, seed: int) -> dict:
    """Timed rollouts of ``steps`` steps after a ``warmup``-step episode."""
    k = policy.queue.execute
    with torch.no_grad():
        rollout(policy, warmup, seed + 1, parts=True)
        calls_before = policy.queue.decoder_calls
        run = rollout(policy, steps, seed, parts=True)
        decoder_calls = policy.queue.decoder_calls - calls_before
        whole = rollout(policy, steps, seed, parts=False)
    enc, mem, queue = (list(col) for col in zip(*run["times"], strict=True))
    step = [sum(t) for t in run["times"]]
    plan = run["replanned"]
    decoder = [q for q, r in zip(queue, plan, strict=True) if r]
    executing = [q for q, r in zip(queue, plan, strict=True) if not r]
    step_med, step_mean = statistics.median(step), statistics.mean(step)
    return {
        "threads": torch.get_num_threads(),
        "steps": steps,
        "warmup_steps": warmup,
        "decoder_calls": decoder_calls,
        "replanning_steps": [i for i, r in enumerate(plan) if r],
        "step": {**summary(step), "mean_ms": step_mean},
        "rate_hz": 1e3 / step_med,
        "rate_hz_from_mean": 1e3 / step_mean,
        "encoder": summary(enc),
        "memory": summary(mem),
        "decoder_per_call": summary(decoder),
        "decoder_amortized_per_step_ms": statistics.median(decoder) / k,
        "queue_without_decoder": summary(executing) if executing else None,
        "policy_call_step": summary([t[0] for t in whole["times"]]),
        "policy_call_matches_parts_max_abs_diff": float(
            (whole["actions"] - run["actions"]).abs().max()
        ),
    }


def measure(
    preset: str, steps: int, warmup: int, threads: list[int], device: torch.device, seed: int
) -> dict:
    """Build one preset, time it at every thread count, and record its memory and size."""
    rss_start = max_rss_mib()
    policy = ReCATPolicy.from_preset(
        preset, action_dim=ACTION_DIM, cameras=CAMERAS, state_dim=STATE_DIM
    )
    policy.set_normalization({"mean": torch.zeros(ACTION_DIM), "std": torch.ones(ACTION_DIM)})
    policy = policy.to(device).eval()
    rss_built = max_rss_mib()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    runs = []
    for n in threads:
        torch.set_num_threads(n)
        runs.append(latency(policy, steps, warmup, seed))
        print(row(preset, runs[-1]), flush=True)
    rss_end = max_rss_mib()
    total, trainable = policy.num_parameters()
    return {
        "preset": preset,
        "summary": policy.summary(),
        "image_size": policy.encoder.image_size,
        "K": policy.decoder.horizon,
        "k": policy.queue.execute,
        "N": policy.queue.num_steps,
        "parameters": {"total": total, "trainable": trainable},
        "peak_memory": {
            "max_rss_mib": rss_end,
            "max_rss_growth_build_mib": rss_built - rss_start,
            "max_rss_growth_rollouts_mib": rss_end - rss_built,
            "cuda_max_memory_allocated_mib": (
                torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None
            ),
        },
        "latency": runs,
    }


def row(preset: str, r: dict) -> str:
    def ms(part: dict) -> str:
        return f"{part['median_ms']:>8.1f}{part['p95_ms']:>8.1f}"

    return (
        f"{preset:<7}{r['threads']:>4}{r['steps']:>4}{ms(r['step'])}{r['step']['mean_ms']:>8.1f}"
        f"{r['rate_hz']:>7.1f}{ms(r['encoder'])}{ms(r['memory'])}{ms(r['decoder_per_call'])}"
        f"{r['decoder_amortized_per_step_ms']:>8.1f}{ms(r['policy_call_step'])}"
    )


HEADER = (
    f"{'preset':<7}{'thr':>4}{'S':>4}{'step':>8}{'p95':>8}{'mean':>8}{'Hz':>7}{'enc':>8}"
    f"{'p95':>8}{'mem':>8}{'p95':>8}{'dec':>8}{'p95':>8}{'dec/k':>8}{'call':>8}{'p95':>8}"
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["small", "paper"])
    parser.add_argument(
        "--steps", type=int, nargs="+", default=[64, 8], help="control steps S, one per preset"
    )
    parser.add_argument("--warmup", type=int, default=5, help="untimed steps (one episode)")
    parser.add_argument(
        "--threads", type=int, nargs="+", default=[2, 1], help="torch thread counts to time"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if len(args.steps) not in (1, len(args.presets)):
        raise ValueError(f"--steps: expected 1 or {len(args.presets)} values, got {args.steps}")
    steps = args.steps * len(args.presets) if len(args.steps) == 1 else args.steps
    if min(steps) < 1:
        raise ValueError(f"--steps: expected S >= 1, got {args.steps}")
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device: cuda requested but torch.cuda.is_available() is False")
    load_before = os.getloadavg()

    print(HEADER)
    print("(ms; dec: per decoder call, dec/k: amortized per step, call: policy(td) as one call)")
    results = []
    for preset, s in zip(args.presets, steps, strict=True):
        result = measure(preset, s, args.warmup, args.threads, device, args.seed)
        results.append(result)
        total, trainable = result["parameters"].values()
        print(
            f"{preset}: {total:,} parameters ({trainable:,} trainable), max RSS "
            f"{result['peak_memory']['max_rss_mib']:.0f} MiB",
            flush=True,
        )
    path = write_results(
        "policy_latency",
        {
            "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "batch": 1,
            "cameras": list(CAMERAS),
            "state_dim": STATE_DIM,
            "action_dim": ACTION_DIM,
            "instruction": INSTRUCTION,
            "timing": (
                "time.perf_counter around policy.encoder, policy.memory, policy.queue per control "
                "step (torch.no_grad, eval, after the warm-up episode); step = their sum; the "
                "decoder runs inside the queue at the replanning steps only; rate_hz = 1000 / "
                "median step ms (the median step executes a queued action; rate_hz_from_mean "
                "includes the replanning steps); policy_call_step times policy(td) in a second "
                "rollout with the same seeds"
            ),
            "load_average_1_5_15min": {"before": load_before, "after": os.getloadavg()},
            "paper_reference": PAPER_REFERENCE,
            "presets": results,
        },
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
