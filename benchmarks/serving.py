"""``recat-rl serve`` against the in-process policy: added latency, batching throughput, isolation.

A ``small``-preset ReCAT policy (random weights, fitted normalization; the numbers do not depend
on the weights) is saved as a checkpoint and served by ``recat-rl serve`` subprocesses on
127.0.0.1 (a free port). Clients are :class:`PolicyClient` threads of this process, each with
its own session and a stream of random observations (uint8 64x64 side and wrist images, float32
state); every loop is bounded (``--steps`` per client).

* **In-process step** (the peer): ``policy(td)`` on a ``[n]`` tensordict of ``n`` rows that
  step together, its ``("next", state)`` carried to the next step as a TorchRL env would
  (``is_init`` at the first step), timed around the call; ``n`` = 1, 4, 16.
* **Added latency** at ``n`` concurrent clients: each client's round-trip time of ``step``
  (encode, websocket, batching wait, batched forward, reply, decode) minus the in-process step
  at batch ``n``: p50 of the client times minus p50 in-process, p99 likewise (the first
  ``--warmup`` steps of each client are left out). "Paired": per step, the client's time minus
  the wall time of the policy forward that served it (``forward_ms`` of the reply), which
  cancels the load drift between the two measurements on a shared machine. Target: p50
  overhead <= 2 ms at 1 client.
* **Throughput** at 16 clients: steps per second over all sessions, on a server that batches
  (``--max-batch 16``) and on one that serves one step at a time (``--max-batch 1``), both
  running (an idle server takes no CPU). The two alternate for ``--rounds`` rounds and the
  ratio is taken per round, so that a change of the machine's speed between them (a shared
  VM's speed drifts within minutes) does not enter it; the median round is reported, with every
  round. Target: ratio >= 4. For scale, the in-process ratio ``16 * p50(batch 1) / p50(batch
  16)`` is what batching alone can give on the machine.
* **Isolation**: 16 clients with different instructions and observation streams run an episode
  concurrently (batched), then each alone on the same server; the largest absolute difference
  of any action. Target: <= 1e-5 for every session.

Everything is measured once per ``--threads`` value (torch threads of the servers and of the
in-process peer; default 1 and torch's default, the latter being what ``recat-rl serve`` runs
with); the load average is recorded (the machine may be shared).

    python benchmarks/serving.py                  # -> benchmarks/results/serving.json
    python benchmarks/serving.py --steps 40 --threads 2
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict
from torchrl.modules import set_recurrent_mode

from _common import write_results
from recat_rl import keys
from recat_rl.modules.configuration import PolicyConfig
from recat_rl.serving import PolicyClient
from recat_rl.training.checkpoint import save_checkpoint
from recat_rl.training.imitation import load_policy

PRESET, CAMERAS, SIZE, STATE_DIM = "small", ("side", "wrist"), 64, 8
INSTRUCTIONS = [
    f"transfer {k} scoops of beans into the {place}"
    for k in ("one", "two", "three", "four")
    for place in ("bowl", "cup", "box", "pot")
]
CLIENTS = (1, 4, 16)


def make_checkpoint(folder: str) -> str:
    config = PolicyConfig(preset=PRESET)
    torch.manual_seed(0)
    policy = config.build()
    policy.set_normalization({"mean": torch.zeros(8), "std": torch.full((8,), 0.1)})
    save_checkpoint(
        folder,
        0,
        model_state=policy.state_dict(),
        model_config=config.to_dict(),
        train_config={},
        trainer_state={"step": 0},
    )
    return folder


def stream(seed: int, steps: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [
        {
            "image": {c: rng.integers(0, 256, (3, SIZE, SIZE), dtype=np.uint8) for c in CAMERAS},
            "state": rng.standard_normal(STATE_DIM).astype(np.float32),
        }
        for _ in range(steps)
    ]


def in_process_ms(policy, n: int, steps: int, warmup: int) -> list[float]:
    """Times (ms) of ``policy(td)`` on ``n`` rows stepping together (module docstring)."""
    streams = [stream(100 + i, steps) for i in range(n)]
    zero = TensorDict({}, [])
    for primer in policy.make_tensordict_primer():
        zero.update(primer.primers.zero())

    def obs(t: int) -> dict:
        out = {
            keys.image(c): torch.stack([torch.from_numpy(s[t]["image"][c]) for s in streams])
            for c in CAMERAS
        }
        out[keys.STATE] = torch.stack([torch.from_numpy(s[t]["state"]) for s in streams])
        return out

    td = torch.stack([zero] * n).to_tensordict()
    td.update(obs(0))
    td.set(keys.IS_INIT, torch.ones(n, 1, dtype=torch.bool))
    td.set(keys.INSTRUCTION, NonTensorStack(*[INSTRUCTIONS[i] for i in range(n)]))
    times = []
    with torch.no_grad(), set_recurrent_mode(False):
        for t in range(steps):
            tic = time.perf_counter()
            out = policy(td)
            times.append(1000 * (time.perf_counter() - tic))
            nxt = out.get("next").clone()  # the policy's next state, as step_mdp carries it
            nxt.update(obs((t + 1) % steps))
            nxt.set(keys.IS_INIT, torch.zeros(n, 1, dtype=torch.bool))
            nxt.set(keys.INSTRUCTION, td.get(keys.INSTRUCTION))
            td = nxt
    return times[warmup:]


class Server:
    """A ``recat-rl serve`` subprocess on 127.0.0.1 with a free port."""

    def __init__(self, checkpoint: str, threads: int, *options: str) -> None:
        command = [sys.executable, "-m", "recat_rl.cli", "serve", "--checkpoint", checkpoint]
        command += ["--port", "0", "--threads", str(threads), "--max-sessions", "16", *options]
        self.process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        line = self.process.stdout.readline().decode()
        found = re.search(r"listening on (ws://\S+)", line)
        if not found:
            self.process.kill()
            raise RuntimeError(f"server did not start: {line!r}")
        self.url = found.group(1)

    def stop(self) -> None:
        self.process.terminate()
        self.process.wait(timeout=60)


def run_clients(url: str, n: int, steps: int, seed0: int = 0) -> dict:
    """``n`` concurrent clients, ``steps`` steps each: per-client actions, times, batches.
    Client ``i`` uses seed ``seed0 + i`` for its observations and noise, and its instruction."""
    out: list[dict | None] = [None] * n
    start = threading.Barrier(n + 1)

    def client(i: int) -> None:
        observations = stream(seed0 + i, steps)
        with PolicyClient(url, timeout_s=120) as c:
            c.reset(INSTRUCTIONS[(seed0 + i) % len(INSTRUCTIONS)], seed=seed0 + i)
            start.wait(timeout=120)
            actions, times, forward, batches = [], [], [], []
            for obs in observations:
                tic = time.perf_counter()
                reply = c.step(obs)
                times.append(1000 * (time.perf_counter() - tic))
                actions.append(reply.action)
                forward.append(reply.forward_ms)
                batches.append(reply.batch)
            out[i] = {
                "actions": np.stack(actions),
                "ms": times,
                "forward_ms": forward,
                "batch": batches,
            }

    threads = [threading.Thread(target=client, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    start.wait(timeout=120)
    tic = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - tic
    if any(o is None for o in out):
        raise RuntimeError("a client failed (see its traceback above)")
    return {"clients": out, "wall_s": wall, "steps_per_s": n * steps / wall}


def pct(values, q: float) -> float:
    return float(np.percentile(values, q))


def measure(folder: str, policy, threads: int, args) -> dict:
    """Latency, isolation and throughput with ``threads`` torch threads (module docstring)."""
    torch.set_num_threads(threads)
    latency, throughput = {}, {}
    server = Server(folder, threads, "--max-batch", "16", "--max-wait-ms", "5")
    try:
        for n in CLIENTS:
            peer = in_process_ms(policy, n, args.steps, args.warmup)
            served = run_clients(server.url, n, args.steps)
            peer += in_process_ms(policy, n, args.steps, args.warmup)  # before and after
            client_ms = [t for c in served["clients"] for t in c["ms"][args.warmup :]]
            paired = [
                t - f
                for c in served["clients"]
                for t, f in zip(c["ms"][args.warmup :], c["forward_ms"][args.warmup :], strict=True)
            ]
            batches = [b for c in served["clients"] for b in c["batch"][args.warmup :]]
            latency[n] = {
                "in_process_p50_ms": pct(peer, 50),
                "in_process_p99_ms": pct(peer, 99),
                "served_p50_ms": pct(client_ms, 50),
                "served_p99_ms": pct(client_ms, 99),
                "overhead_p50_ms": pct(client_ms, 50) - pct(peer, 50),
                "overhead_p99_ms": pct(client_ms, 99) - pct(peer, 99),
                "paired_overhead_p50_ms": pct(paired, 50),
                "paired_overhead_p99_ms": pct(paired, 99),
                "mean_batch": float(np.mean(batches)),
            }
        concurrent = run_clients(server.url, 16, args.isolation_steps, seed0=1000)
        alone = [
            run_clients(server.url, 1, args.isolation_steps, seed0=1000 + i)["clients"][0]
            for i in range(16)
        ]
        single = Server(folder, threads, "--max-batch", "1")
        try:
            rounds = []
            for _ in range(args.rounds):
                batched = run_clients(server.url, 16, args.steps)
                one = run_clients(single.url, 16, args.steps)
                rounds.append(
                    {
                        "batched_steps_per_s": batched["steps_per_s"],
                        "batched_mean_batch": float(
                            np.mean([b for c in batched["clients"] for b in c["batch"]])
                        ),
                        "one_at_a_time_steps_per_s": one["steps_per_s"],
                        "ratio": batched["steps_per_s"] / one["steps_per_s"],
                    }
                )
        finally:
            single.stop()
    finally:
        server.stop()
    diffs = [
        float(np.abs(c["actions"] - a["actions"]).max())
        for c, a in zip(concurrent["clients"], alone, strict=True)
    ]
    throughput |= sorted(rounds, key=lambda r: r["ratio"])[len(rounds) // 2]  # the median
    throughput["rounds"] = rounds
    # the most batching can give on this machine: 16 in-process batch-1 steps vs one batch-16 step
    throughput["in_process_ratio"] = (
        16 * latency[1]["in_process_p50_ms"] / latency[16]["in_process_p50_ms"]
    )
    return {
        "latency_ms": {str(n): v for n, v in latency.items()},
        "throughput_16_clients": throughput,
        "isolation": {
            "clients": 16,
            "steps": args.isolation_steps,
            "max_abs_diff_per_session": diffs,
            "max_abs_diff": max(diffs),
            "concurrent_mean_batch": float(
                np.mean([b for c in concurrent["clients"] for b in c["batch"]])
            ),
        },
        "targets_met": {
            "p50_overhead_1_client_le_2ms": latency[1]["overhead_p50_ms"] <= 2.0,
            "paired_p50_overhead_1_client_le_2ms": latency[1]["paired_overhead_p50_ms"] <= 2.0,
            "throughput_ratio_16_clients_ge_4": throughput["ratio"] >= 4.0,
            "isolation_max_abs_diff_le_1e-5": max(diffs) <= 1e-5,
        },
    }


def print_run(threads: int, run: dict) -> None:
    print(
        f"torch threads {threads}\n"
        f"{'clients':>7} {'in-proc p50':>11} {'p99':>7} {'served p50':>10} {'p99':>7} "
        f"{'+p50':>6} {'+p99':>6} {'paired +p50':>11} {'+p99':>6} {'batch':>5}   (ms)"
    )
    for n, row in run["latency_ms"].items():
        print(
            f"{n:>7} {row['in_process_p50_ms']:>11.2f} {row['in_process_p99_ms']:>7.2f} "
            f"{row['served_p50_ms']:>10.2f} {row['served_p99_ms']:>7.2f} "
            f"{row['overhead_p50_ms']:>6.2f} {row['overhead_p99_ms']:>6.2f} "
            f"{row['paired_overhead_p50_ms']:>11.2f} {row['paired_overhead_p99_ms']:>6.2f} "
            f"{row['mean_batch']:>5.1f}"
        )
    tp = run["throughput_16_clients"]
    per_round = ", ".join(f"{r['ratio']:.2f}" for r in tp["rounds"])
    print(
        f"throughput at 16 clients: batched {tp['batched_steps_per_s']:.1f} steps/s, "
        f"one at a time {tp['one_at_a_time_steps_per_s']:.1f} steps/s, "
        f"ratio {tp['ratio']:.2f}x (median of rounds {per_round}; target >= 4; in "
        f"process, batch 16 vs 16 x batch 1: {tp['in_process_ratio']:.2f}x)"
    )
    diff = run["isolation"]["max_abs_diff"]
    print(f"isolation: max |batched - alone| = {diff:.2e} over 16 sessions (target <= 1e-5)")
    print(f"targets met: {run['targets_met']}\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=60, help="steps per client per run")
    parser.add_argument("--warmup", type=int, default=4, help="first steps left out of latency")
    parser.add_argument(
        "--threads",
        type=int,
        nargs="+",
        default=sorted({1, torch.get_num_threads()}),
        help="torch thread counts, each measured in full (server and peer; default: 1 and "
        "torch's default, which is what `recat-rl serve` uses)",
    )
    parser.add_argument("--isolation-steps", type=int, default=12)
    parser.add_argument("--rounds", type=int, default=3, help="throughput rounds (odd: a median)")
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error(f"--rounds: expected an int >= 1, got {args.rounds}")
    if min(args.threads) < 1:
        parser.error(f"--threads: expected ints >= 1, got {args.threads}")
    load_before = os.getloadavg()
    folder = make_checkpoint(tempfile.mkdtemp(prefix="serving-bench-"))
    policy = load_policy(folder)
    runs = {}
    for threads in args.threads:
        runs[str(threads)] = measure(folder, policy, threads, args)
        print_run(threads, runs[str(threads)])
    payload = {
        "preset": PRESET,
        "image_size": SIZE,
        "cameras": list(CAMERAS),
        "steps_per_client": args.steps,
        "warmup": args.warmup,
        "server": {"max_batch": 16, "max_wait_ms": 5},
        "by_torch_threads": runs,
        "load_average_1_5_15min": {"before": load_before, "after": os.getloadavg()},
    }
    print(f"wrote {write_results('serving', payload)}")


if __name__ == "__main__":
    main()
