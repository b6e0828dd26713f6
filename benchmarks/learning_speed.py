"""Learning per second of imitation training: where a step's time goes, and loss against time.

For the demo's training configuration (``recat-rl demo``: tiny preset, 32 px, the dataset's two
cameras, batches of 2 whole episodes, ``decoder_steps`` chunk targets per episode) and both
policies of the comparison (``recat`` and ``no_memory``, :mod:`recat_rl.training.methods`):

1. **profile**: the median time of a training step split into data (the batch function),
   encoder forward (``policy.encoder``), memory forward (``policy.memory``), decoder and loss
   (the rest of ``policy.loss``), backward, and optimizer (gradient clipping + AdamW step);
2. **curve**: a training run of the real :class:`~recat_rl.training.trainer.Trainer` (AdamW,
   warmup + cosine, EMA, clipping) whose step count is set from the profiled step time so that
   it lasts about ``--budget`` seconds; every ``budget / evals`` seconds the clock stops and the
   *fit loss* is measured: ``policy.loss`` on every episode of the dataset, every step's chunk
   (``decoder_steps=None``), with fixed flow noise and times (a seeded generator), in eval mode.
   The curve is that loss against the training clock.

Each configuration runs in its own subprocess, one at a time (``--parallel``: all at once, so
that a machine shared with other jobs loads every configuration alike); ``--tree LABEL=SRC`` runs it
against another checkout's package (``PYTHONPATH=SRC``), e.g. the code before a change::

    git worktree add /tmp/before 571b633
    python benchmarks/learning_speed.py --data /tmp/ds_speed --tree before=/tmp/before/src

The script uses only APIs both trees have (``EpisodeBatches(path, batch_size)``,
``merged_storage``, ``PolicyConfig``, ``Trainer``, ``policy.loss``; the policy configuration
and ``EpisodeBatches`` from where the tree has them, the nested configuration or the first
release's flat one); a tree that has
``recat_rl.training.loss.ReCATLoss`` trains through it, as ``recat-rl train`` does.
``--after`` gives the training options of the "after" configuration (``decoder_steps``,
``batch_size``, ``lr``, and ``amp``: ``"bf16"`` runs the loss's forward under bf16 autocast on
the CPU, as ``TrainConfig.amp`` does; the fit loss is always measured in float32). The clock
is the process's CPU time (``--threads`` threads, 1 by default): on a machine shared with
other jobs it is what a quiet machine's wall time would be, where wall time measures the
neighbours; both are recorded. The *learning-per-
second ratio* of a method is ``T / t``: ``T`` the before run's clock at its end, ``t`` the
clock at which the after run's fit loss first reaches the before run's final fit loss (linear
interpolation between evaluations; ``None`` if it never does).

Writes ``benchmarks/results/learning_speed.json`` and ``learning_speed.png`` (fit loss against
the clock, before and after, both policies) and prints a table. The dataset::

    recat-rl collect --task count --episodes 6 --out /tmp/ds_speed --image-size 32 --layout-seed 0
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

METHODS = ("recat", "no_memory")


# -- worker (runs inside the tree under test) -----------------------------------------------------
def _worker(args: argparse.Namespace) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    import recat_rl
    from recat_rl import keys
    from recat_rl.data.dataset import dataset_stats
    from recat_rl.data.episodes import merged_storage
    from recat_rl.training.config import TrainConfig
    from recat_rl.training.methods import method_config
    from recat_rl.training.trainer import Trainer

    opts = json.loads(args.options)
    try:  # the nested policy configuration (since e0b00fe)
        from recat_rl.modules.configuration import DecoderConfig, PolicyConfig
        from recat_rl.training.data import EpisodeBatches

        decoder = DecoderConfig(decoder_steps=opts["decoder_steps"])
        base = PolicyConfig(preset="tiny", decoder=decoder)
    except ImportError:  # the flat one before it, e.g. 571b633 (the first release)
        from recat_rl.training.imitation import EpisodeBatches, PolicyConfig

        base = PolicyConfig(preset="tiny", image_size=32, decoder_steps=opts["decoder_steps"])
    torch.manual_seed(args.seed)
    data = EpisodeBatches(args.data, opts["batch_size"])
    config = method_config(args.method, base).for_data(data)
    policy = config.build()
    policy.set_normalization(dataset_stats(args.data)[keys.ACTION])
    eval_batches = _episodes(merged_storage(args.data))

    def fit_loss() -> float:
        was, policy.decoder_steps = policy.decoder_steps, None
        policy.eval()
        g = torch.Generator().manual_seed(1234)
        with torch.no_grad():
            losses = [float(policy.loss(b, g)) for b in eval_batches]
        policy.train()
        policy.decoder_steps = was
        return statistics.fmean(losses)

    result = {"package": recat_rl.__file__, "options": opts, "method": args.method}
    initial = {k: v.clone() for k, v in policy.state_dict().items()}
    amp = opts.get("amp", "off")  # bf16 autocast of the loss's forward, as the trainer's
    result["profile"] = _profile(policy, data, args.profile_steps, torch, amp == "bf16")
    policy.load_state_dict(initial)  # the curve starts from the built policy
    torch.manual_seed(args.seed)
    step_s = result["profile"]["step_s"]
    steps = max(10, int(args.budget / step_s))
    result["steps"] = steps
    out = tempfile.mkdtemp(prefix="learning_speed_")
    cfg = TrainConfig(
        steps=steps,
        batch_size=opts["batch_size"],
        lr=opts["lr"],
        warmup_steps=max(1, steps // 20),
        log_every=max(1, steps // 20),
        checkpoint_every=steps,
        out_dir=out,
        seed=args.seed,
        logger="none",
        device="cpu",
        **({"amp": amp} if "amp" in opts else {}),  # a tree from before the option has none
    )
    curve = []
    clock = {"cpu": 0.0, "wall": 0.0, "mark": None, "next": 0.0}

    def batches(step, generator):
        now = (time.process_time(), time.perf_counter())
        if clock["mark"] is not None:
            clock["cpu"] += now[0] - clock["mark"][0]
            clock["wall"] += now[1] - clock["mark"][1]
        if clock["cpu"] >= clock["next"]:
            curve.append(
                {
                    "step": step,
                    "cpu_s": clock["cpu"],
                    "wall_s": clock["wall"],
                    "fit_loss": fit_loss(),
                }
            )
            clock["next"] += args.budget / args.evals
        batch = data(step, generator)
        clock["mark"] = (time.process_time(), time.perf_counter())
        return batch

    try:
        from recat_rl.training.loss import ReCATLoss

        loss = ReCATLoss(policy)
    except ImportError:  # a tree from before the loss module
        loss = policy.loss
    trainer = Trainer(policy, loss, batches, cfg, model_config=config.to_dict())
    os.environ.setdefault("TQDM_DISABLE", "1")
    trainer.fit()
    now = (time.process_time(), time.perf_counter())
    clock["cpu"] += now[0] - clock["mark"][0]
    clock["wall"] += now[1] - clock["mark"][1]
    curve.append(
        {"step": steps, "cpu_s": clock["cpu"], "wall_s": clock["wall"], "fit_loss": fit_loss()}
    )
    ema = trainer.ema_model
    if ema is not None:
        raw = {k: v.clone() for k, v in policy.state_dict().items()}
        policy.load_state_dict(ema.state_dict())
        result["final_ema_fit_loss"] = fit_loss()
        policy.load_state_dict(raw)
    result["curve"] = curve
    return result


def _episodes(storage) -> list:
    """Every episode of a dataset's merged storage as a ``[1, T]`` batch, all steps valid."""
    import torch
    from tensordict import NonTensorStack

    from recat_rl import keys

    data = storage[: len(storage)]
    lengths = torch.unique_consecutive(data.get("episode"), return_counts=True)[1].tolist()
    batches, start = [], 0
    for length in lengths:
        ep = data[start : start + length]
        start += length
        batch = ep.exclude(keys.INSTRUCTION, "next").to_tensordict().unsqueeze(0)
        batch["mask"] = torch.ones(1, length, dtype=torch.bool)
        batch[keys.INSTRUCTION] = NonTensorStack.from_list([[ep[0].get(keys.INSTRUCTION)] * length])
        batches.append(batch)
    return batches


def _profile(policy, data, n: int, torch, bf16: bool = False) -> dict:
    """Median seconds of each part of a training step (the module docstring's split), the
    loss's forward under bf16 autocast with ``bf16``."""
    parts: dict[str, list[float]] = {}

    def timed(name, module):
        def pre(m, a):
            parts.setdefault(name, []).append(-time.process_time())

        def post(m, a, o):
            parts[name][-1] += time.process_time()

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)

    timed("encoder_fwd", policy.encoder)
    if policy.memory is not None:
        timed("memory_fwd", policy.memory)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    gen = torch.Generator().manual_seed(0)
    rows = []
    for i in range(n + 1):
        t0 = time.process_time()
        batch = data(i, gen)
        t1 = time.process_time()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = policy.loss(batch)
        t2 = time.process_time()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t3 = time.process_time()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        t4 = time.process_time()
        rows.append(
            {
                "data": t1 - t0,
                "loss_fwd": t2 - t1,
                "backward": t3 - t2,
                "optimizer": t4 - t3,
                "frames": batch.numel(),
            }
        )
    rows, parts = rows[1:], {k: v[1:] for k, v in parts.items()}  # the first step warms up
    for i, row in enumerate(rows):
        row["encoder_fwd"] = parts["encoder_fwd"][i]
        row["memory_fwd"] = parts["memory_fwd"][i] if "memory_fwd" in parts else 0.0
        row["decoder_loss_fwd"] = row["loss_fwd"] - row["encoder_fwd"] - row["memory_fwd"]
        row["step"] = row["data"] + row["loss_fwd"] + row["backward"] + row["optimizer"]
    names = [
        "data",
        "encoder_fwd",
        "memory_fwd",
        "decoder_loss_fwd",
        "backward",
        "optimizer",
        "step",
    ]
    out = {f"{k}_s": statistics.median(r[k] for r in rows) for k in names}
    out["frames_per_batch"] = statistics.median(r["frames"] for r in rows)
    return out


# -- driver -------------------------------------------------------------------------------------
def _start(src: str, method: str, options: dict, args: argparse.Namespace):
    """Start one worker (a subprocess on the package under ``src``); returns (process, path)."""
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        out = f.name
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        "--method",
        method,
        "--out",
        out,
        "--options",
        json.dumps(options),
        "--data",
        args.data,
        "--budget",
        str(args.budget),
        "--evals",
        str(args.evals),
        "--threads",
        str(args.threads),
        "--profile-steps",
        str(args.profile_steps),
        "--seed",
        str(args.seed),
    ]
    env = {**os.environ, "PYTHONPATH": src, "TQDM_DISABLE": "1"}
    return subprocess.Popen(cmd, env=env), out


def _finish(process, out: str) -> dict:
    if process.wait() != 0:
        raise RuntimeError(f"worker {process.args[3:6]} failed with exit code {process.returncode}")
    result = json.loads(Path(out).read_text())
    os.unlink(out)
    return result


def _reach(curve: list[dict], target: float) -> float | None:
    """The clock at which ``curve``'s fit loss first reaches ``target`` (interpolated)."""
    for a, b in itertools.pairwise(curve):
        if b["fit_loss"] <= target:
            if a["fit_loss"] <= target:
                return a["cpu_s"]
            f = (a["fit_loss"] - target) / (a["fit_loss"] - b["fit_loss"])
            return a["cpu_s"] + f * (b["cpu_s"] - a["cpu_s"])
    return None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default="/tmp/ds_speed")
    p.add_argument(
        "--tree",
        action="append",
        default=[],
        help="LABEL=SRC: also run against the package under SRC (e.g. before=...)",
    )
    p.add_argument("--before", default='{"decoder_steps": 64, "batch_size": 2, "lr": 0.001}')
    p.add_argument("--after", default='{"decoder_steps": 64, "batch_size": 2, "lr": 0.001}')
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    p.add_argument("--budget", type=float, default=120.0, help="CPU seconds of training per run")
    p.add_argument("--evals", type=int, default=8, help="fit-loss evaluations per run")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--profile-steps", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--parallel",
        action="store_true",
        help="run every configuration at once (each still on --threads threads)",
    )
    p.add_argument("--name", default="learning_speed")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--method", help=argparse.SUPPRESS)
    p.add_argument("--options", help=argparse.SUPPRESS)
    p.add_argument("--out", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        Path(args.out).write_text(json.dumps(_worker(args)))
        return

    here = str(Path(__file__).resolve().parents[1] / "src")
    trees = [tuple(t.split("=", 1)) for t in args.tree] + [("after", here)]
    options = {"after": json.loads(args.after)}
    options.update({label: json.loads(args.before) for label, _ in trees if label != "after"})
    load0 = os.getloadavg()
    runs: dict[str, dict[str, dict]] = {}
    jobs = [(label, method, src) for method in args.methods for label, src in trees]
    started = []
    for label, method, src in jobs:
        print(f"{method} / {label} ({src}) ...", flush=True)
        started.append((label, method, _start(src, method, options[label], args)))
        if not args.parallel:
            runs.setdefault(label, {})[method] = _finish(*started.pop()[2])
    for label, method, job in started:
        runs.setdefault(label, {})[method] = _finish(*job)
    summary = {}
    if "before" in runs:
        for method in args.methods:
            before, after = runs["before"][method], runs["after"][method]
            target = before["curve"][-1]["fit_loss"]
            t = _reach(after["curve"], target)
            summary[method] = {
                "before_final_fit_loss": target,
                "after_final_fit_loss": after["curve"][-1]["fit_loss"],
                "before_clock_s": before["curve"][-1]["cpu_s"],
                "after_clock_to_before_final_loss_s": t,
                "learning_per_second_ratio": None
                if t is None
                else before["curve"][-1]["cpu_s"] / t,
                "step_time_ratio": before["profile"]["step_s"] / after["profile"]["step_s"],
            }
    payload = {
        "command": " ".join([os.path.basename(sys.executable), *sys.argv]),
        "budget_cpu_s": args.budget,
        "threads": args.threads,
        "parallel": args.parallel,
        "load_average": {"start": load0, "end": os.getloadavg()},
        "runs": runs,
        "summary": summary,
    }
    sys.path.insert(0, str(Path(__file__).parent))
    from _common import RESULTS, write_results

    path = write_results(args.name, payload)
    _plot(runs, RESULTS / f"{args.name}.png")
    _table(runs, summary)
    print(f"wrote {path}")


def _plot(runs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, per in runs.items():
        for method, r in per.items():
            xs = [c["cpu_s"] for c in r["curve"]]
            ys = [c["fit_loss"] for c in r["curve"]]
            ax.plot(xs, ys, "-o" if label == "after" else "--s", ms=3, label=f"{method} {label}")
    ax.set_xlabel("training clock (CPU seconds, evaluation excluded)")
    ax.set_ylabel("fit loss (all chunks, fixed noise)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _table(runs: dict, summary: dict) -> None:
    cols = [
        "data",
        "encoder_fwd",
        "memory_fwd",
        "decoder_loss_fwd",
        "backward",
        "optimizer",
        "step",
    ]
    print("| run | " + " | ".join(f"{c} ms" for c in cols) + " | steps | final fit loss |")
    print("|---|" + "---:|" * (len(cols) + 2))
    for label, per in runs.items():
        for method, r in per.items():
            cells = " | ".join(f"{1000 * r['profile'][c + '_s']:.0f}" for c in cols)
            print(
                f"| {method} {label} | {cells} | {r['steps']} | {r['curve'][-1]['fit_loss']:.4f} |"
            )
    for method, s in summary.items():
        print(
            f"{method}: learning-per-second ratio {s['learning_per_second_ratio']}, "
            f"step-time ratio {s['step_time_ratio']:.2f}"
        )


if __name__ == "__main__":
    main()
