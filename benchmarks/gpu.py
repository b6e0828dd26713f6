"""The GPU checks of issue 15, as one prepared script (about 10 minutes on an H100).

1. Every fast kernel (:mod:`recat_rl.ops.backends`: fla, mamba_ssm) against the ``"torch"``
   reference on the same inputs: chunked (with resets at several positions, a length that is no
   chunk multiple, a nonzero initial state) and one step, forward (outputs, final states) and
   gradients of every input, in float32 and bf16. The reference runs in float32 on the same
   (rounded) values. A backend that does not import is recorded with its reason.
2. The ``paper`` preset's policy step at batch 1 (``benchmarks/policy_latency.py``'s rollout):
   float32, bf16 autocast, and bf16 with the memory compiled with
   ``torch.compile(mode="reduce-overhead")`` (CUDA graphs). Goal: <= 5 ms on an H100 (the paper
   reports 59 ms on an RTX 4060 Ti).
3. Training throughput of the ``paper`` preset at batch 32 (episodes of 32 steps, bf16
   autocast, AdamW): episodes/s and frames/s.
4. ManiSkill3 ``physx_cuda`` steps/s at 1, 64 and 1,024 scenes (``benchmarks/maniskill.py``).

Writes ``benchmarks/results/gpu.json`` with the device's name; a section that fails records its
error and the others still run. Needs the ``cuda`` extra installed (``pip install -e .[cuda]``,
plus ``mani-skill`` for section 4). Without a CUDA device it exits with status 2 and writes
nothing.

    python benchmarks/gpu.py
    python benchmarks/gpu.py --sections kernels policy
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback
import types

import torch
import torch.nn.functional as F

SECTIONS = ("kernels", "policy", "training", "maniskill")
RULES = ("mamba2", "mamba3", "gated_deltanet", "gated_deltanet2")


# -- 1. kernels ----------------------------------------------------------------------------
def kernel_inputs(rule: str, B: int, T: int, device) -> tuple[dict, dict, tuple]:
    """float32 inputs ``[B, T, ...]`` (differentiable), constants, and an initial state."""
    g = torch.Generator(device="cpu").manual_seed(0)

    def rn(*s):
        return torch.randn(*s, generator=g).to(device)

    def ru(*s):
        return torch.rand(*s, generator=g).to(device)

    H, P, N, K, V = 4, 64, 64, 64, 64
    if rule in ("mamba2", "mamba3"):
        d = dict(x=rn(B, T, H, P), dt=0.01 + 0.1 * ru(B, T, H), B=rn(B, T, H, N), C=rn(B, T, H, N))
        c = dict(D=rn(H))
        if rule == "mamba2":
            c["A"] = -0.5 - ru(H)
            return d, c, (rn(B, H, P, N),)
        d.update(A=-0.5 - ru(B, T, H), trap=rn(B, T, H), angles=rn(B, T, H, N // 4))
        return d, c, (rn(B, H, P, N), 6.28 * ru(B, H, N // 4), rn(B, H, N), rn(B, H, P))
    q, k = (F.normalize(rn(B, T, H, K), dim=-1) for _ in "qk")
    d = dict(q=q, k=k, v=rn(B, T, H, V))
    if rule == "gated_deltanet":
        d.update(log_alpha=-0.1 * ru(B, T, H), beta=ru(B, T, H))
    else:
        d.update(log_decay=-0.1 * ru(B, T, H, K), erase=ru(B, T, H, K), write=ru(B, T, H, V))
    return d, {}, (rn(B, H, K, V),)


def call(rule: str, form: str, d: dict, c: dict, state: tuple, reset, backend: str):
    """The public kernel of ``rule`` / ``form`` on ``backend``; returns ``(y, state tuple)``."""
    from recat_rl.ops.gated_delta_rule import gated_delta_rule_chunked, gated_delta_rule_step
    from recat_rl.ops.gated_delta_rule2 import gated_delta_rule2_chunked, gated_delta_rule2_step
    from recat_rl.ops.mamba3 import Mamba3State, mamba3_chunked, mamba3_step
    from recat_rl.ops.ssd import ssd_chunked, ssd_step

    if form == "step":
        d = {k: v[:, 0] for k, v in d.items()}
    kw = dict(backend=backend)
    if rule == "mamba2":
        if form == "step":
            y, h = ssd_step(**d, **c, state=state[0], **kw)
        else:
            y, h = ssd_chunked(**d, **c, state=state[0], reset=reset, **kw)
        return y, (h,)
    if rule == "mamba3":
        s = Mamba3State(*state, torch.zeros_like(state[1]))  # angle_lo: no rounding error yet
        if form == "step":
            y, s = mamba3_step(**d, **c, state=s, **kw)
        else:
            y, s = mamba3_chunked(**d, **c, state=s, reset=reset, **kw)
        return y, tuple(s)[:4]  # the fast kernels carry no angle_lo: compare the official four
    chunked, step = {
        "gated_deltanet": (gated_delta_rule_chunked, gated_delta_rule_step),
        "gated_deltanet2": (gated_delta_rule2_chunked, gated_delta_rule2_step),
    }[rule]
    if form == "step":
        o, S = step(*d.values(), state[0], **kw)
    else:
        o, S = chunked(*d.values(), state=state[0], reset=reset, **kw)
    return o, (S,)


def max_rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def compare(rule: str, backend: str, form: str, dtype: torch.dtype, device) -> dict:
    """Forward and gradient errors of ``backend`` against ``"torch"``."""
    B, T = 2, 300
    d, c, state = kernel_inputs(rule, B, T, device)
    reset = torch.zeros(B, T, dtype=torch.bool, device=device)
    reset[0, [5, 63, 64, 200]] = True
    reset[1, 0] = True
    rounded = {k: v.to(dtype) for k, v in d.items()}
    results = {}
    runs = {}
    for name, inputs in (("torch", {k: v.float() for k, v in rounded.items()}), (backend, rounded)):
        leaves = {k: v.detach().clone().requires_grad_() for k, v in inputs.items()}
        tic = time.perf_counter()
        y, s = call(rule, form, leaves, c, state, reset, name)
        weights = torch.Generator(device="cpu").manual_seed(1)
        loss = sum(
            (t.float() * torch.randn(t.shape, generator=weights).to(device)).sum() for t in (y, *s)
        )
        loss.backward()
        torch.cuda.synchronize()
        runs[name] = (y, s, {k: v.grad for k, v in leaves.items()}, time.perf_counter() - tic)
    y0, s0, g0, _ = runs["torch"]
    y1, s1, g1, seconds = runs[backend]
    results["y"] = max_rel(y1, y0)
    results["states"] = [max_rel(a, b) for a, b in zip(s1, s0, strict=True)]
    results["grads"] = {k: max_rel(g1[k], g0[k]) for k in g0 if g0[k] is not None}
    results["state_dtypes"] = [str(t.dtype) for t in s1]
    results["seconds_with_backward"] = seconds
    return results


def kernels_section(device) -> dict:
    from recat_rl.ops.backends import PREFERENCE, missing

    out = {}
    for rule in RULES:
        for backend in PREFERENCE[rule]:
            if backend == "torch":
                continue
            key = f"{rule}/{backend}"
            reason = missing(backend, rule)
            if reason is not None:
                out[key] = {"status": f"not run: {reason}"}
                continue
            entry = {}
            for form in ("chunked", "step"):
                for dtype in (torch.float32, torch.bfloat16):
                    name = f"{form}/{str(dtype).removeprefix('torch.')}"
                    try:
                        entry[name] = compare(rule, backend, form, dtype, device)
                    except Exception as e:  # record and go on: one kernel must not hide the rest
                        entry[name] = {"error": f"{type(e).__name__}: {e}"}
                    print(f"  {key:<28}{name:<18}{entry[name]}", flush=True)
            out[key] = entry
    return out


# -- 2. policy step ------------------------------------------------------------------------
def policy_section(device, steps: int) -> dict:
    import policy_latency as pl
    from recat_rl.modules import ReCATPolicy
    from recat_rl.ops.backends import backend_report

    policy = ReCATPolicy.from_preset(
        "paper", action_dim=pl.ACTION_DIM, cameras=pl.CAMERAS, state_dim=pl.STATE_DIM
    )
    policy.set_normalization({"mean": torch.zeros(pl.ACTION_DIM), "std": torch.ones(pl.ACTION_DIM)})
    policy = policy.to(device).eval()
    out = {"backends": backend_report(device), "paper_reference": pl.PAPER_REFERENCE}
    variants = [("float32", None, False), ("bf16_autocast", torch.bfloat16, False)]
    variants.append(("bf16_autocast_compiled_memory", torch.bfloat16, True))
    for name, dtype, compiled in variants:
        try:
            if compiled:
                policy.memory = torch.compile(policy.memory, mode="reduce-overhead")
            with torch.autocast("cuda", dtype=dtype or torch.float32, enabled=dtype is not None):
                r = pl.latency(policy, steps, warmup=16, seed=0)
            out[name] = {
                "step": r["step"],
                "memory": r["memory"],
                "encoder": r["encoder"],
                "decoder_per_call": r["decoder_per_call"],
                "policy_call_step": r["policy_call_step"],
                "goal_5ms_met": r["step"]["median_ms"] <= 5.0,
            }
        except Exception as e:
            out[name] = {"error": f"{type(e).__name__}: {e}", "trace": traceback.format_exc()}
        print(f"  policy {name}: {out[name].get('step', out[name].get('error'))}", flush=True)
    out["peak_memory_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
    return out


# -- 3. training ---------------------------------------------------------------------------
def training_section(device, batch: int, T: int, iters: int) -> dict:
    from tensordict import NonTensorStack, TensorDict

    import policy_latency as pl
    from recat_rl.modules import ReCATPolicy

    policy = ReCATPolicy.from_preset(
        "paper", action_dim=pl.ACTION_DIM, cameras=pl.CAMERAS, state_dim=pl.STATE_DIM
    )
    policy.set_normalization({"mean": torch.zeros(pl.ACTION_DIM), "std": torch.ones(pl.ACTION_DIM)})
    policy = policy.to(device).train()
    size = policy.encoder.image_size
    g = torch.Generator(device="cpu").manual_seed(0)
    td = TensorDict(
        {
            **{
                ("observation", "image", cam): torch.randint(
                    0, 256, (batch, T, 3, size, size), dtype=torch.uint8, generator=g
                )
                for cam in pl.CAMERAS
            },
            ("observation", "state"): torch.randn(batch, T, pl.STATE_DIM, generator=g),
            "action": 0.1 * torch.randn(batch, T, pl.ACTION_DIM, generator=g),
            "is_init": torch.zeros(batch, T, 1, dtype=torch.bool),
        },
        batch_size=[batch, T],
    )
    td["is_init"][:, 0] = True
    td["is_init"][::4, T // 2] = True  # episodes starting inside some rows: resets in the scan
    td = td.to(device)
    td["language_instruction"] = NonTensorStack.from_list([[pl.INSTRUCTION] * T] * batch)
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    times = []
    torch.cuda.reset_peak_memory_stats(device)
    for i in range(iters + 2):
        torch.cuda.synchronize()
        tic = time.perf_counter()
        with torch.autocast("cuda", dtype=torch.bfloat16):
            loss = policy.loss(td)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        torch.cuda.synchronize()
        if i >= 2:
            times.append(time.perf_counter() - tic)
    per_iter = sorted(times)[len(times) // 2]
    return {
        "batch": batch,
        "T": T,
        "iters": iters,
        "median_s_per_iter": per_iter,
        "episodes_per_s": batch / per_iter,
        "frames_per_s": batch * T / per_iter,
        "loss_finite": bool(torch.isfinite(loss)),
        "peak_memory_mib": torch.cuda.max_memory_allocated(device) / 2**20,
    }


# -- 4. ManiSkill --------------------------------------------------------------------------
def maniskill_section(steps: int) -> list[dict]:
    import maniskill

    args = types.SimpleNamespace(steps=steps, gpu_steps=steps, warmup=10, image_size=64)
    rows = []
    for obs_mode in ("state", "rgb"):
        for n in maniskill.GPU_ENVS:
            row = {"task": "PickCube-v1", "sim": "physx_cuda", "obs_mode": obs_mode, "num_envs": n}
            try:
                row["steps_per_s"] = maniskill.rate("PickCube-v1", obs_mode, n, "cuda", args)
            except Exception as e:
                row["error"] = f"{type(e).__name__}: {e}"
            rows.append(row)
            print(f"  maniskill {row}", flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS))
    parser.add_argument("--policy-steps", type=int, default=64)
    parser.add_argument("--train-batch", type=int, default=32)
    parser.add_argument("--train-T", type=int, default=32)
    parser.add_argument("--train-iters", type=int, default=5)
    parser.add_argument("--maniskill-steps", type=int, default=100)
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        print(
            "benchmarks/gpu.py: no CUDA device on this machine; it measures nothing here and "
            "writes nothing (benchmarks/results/gpu.json is only written by a run on a GPU).",
            file=sys.stderr,
        )
        return 2
    from _common import write_results

    device = torch.device("cuda")
    results = {"device": torch.cuda.get_device_name(device), "sections": {}}
    for section in args.sections:
        print(f"[{section}]", flush=True)
        tic = time.perf_counter()
        try:
            if section == "kernels":
                value = kernels_section(device)
            elif section == "policy":
                value = policy_section(device, args.policy_steps)
            elif section == "training":
                value = training_section(device, args.train_batch, args.train_T, args.train_iters)
            else:
                value = maniskill_section(args.maniskill_steps)
        except Exception as e:
            value = {"error": f"{type(e).__name__}: {e}", "trace": traceback.format_exc()}
            print(f"  {section} failed: {value['error']}", flush=True)
        results["sections"][section] = {"seconds": time.perf_counter() - tic, "result": value}
    path = write_results("gpu", results)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
