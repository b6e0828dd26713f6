"""Benchmark of the ManiSkill3 envs (``recat_rl.envs.maniskill.make_env``): steps/s.

Rows (random actions from the action spec, steps of the TorchRL env, resets included, after a
warm-up of ``--warmup`` steps; a row's rate counts every scene, steps x num_envs / seconds):

* CPU (``physx_cpu``, lavapipe rendering): one scene, ``obs_mode`` state and rgb
  (``--image-size``, default 64), for PickCube-v1 and RecatCount-v1;
* CUDA (``physx_cuda``, one process): 1, 64 and 1024 scenes, state and rgb, when a GPU is
  visible; otherwise those rows are recorded as ``"not measured: no GPU lent"``.

Writes ``benchmarks/results/maniskill.json`` and prints a table.

    python benchmarks/maniskill.py               # ~2 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from _common import write_results
from recat_rl.envs.maniskill import make_env

TASKS = ("PickCube-v1", "RecatCount-v1")
GPU_ENVS = (1, 64, 1024)


def rate(env_id: str, obs_mode: str, num_envs: int, device: str, args) -> float:
    """Scene-steps per second of ``env_id`` with random actions."""
    env = make_env(env_id, num_envs, obs_mode=obs_mode, device=device, image_size=args.image_size)
    try:
        td = env.reset(seed=0)
        steps = args.steps if device == "cpu" else args.gpu_steps
        for i in range(args.warmup + steps):
            if i == args.warmup:
                if device != "cpu":
                    torch.cuda.synchronize()
                tic = time.perf_counter()
            td = env.step_and_maybe_reset(env.rand_action(td))[1]
        if device != "cpu":
            torch.cuda.synchronize()
        return steps * num_envs / (time.perf_counter() - tic)
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--gpu-steps", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--image-size", type=int, default=64)
    args = parser.parse_args()
    rows = []
    for env_id in TASKS:
        for obs_mode in ("state", "rgb"):
            sps = rate(env_id, obs_mode, 1, "cpu", args)
            rows.append(
                {
                    "task": env_id,
                    "sim": "physx_cpu",
                    "obs_mode": obs_mode,
                    "num_envs": 1,
                    "steps_per_s": round(sps, 1),
                }
            )
    gpu = torch.cuda.is_available()
    for env_id in TASKS:
        for obs_mode in ("state", "rgb"):
            for n in GPU_ENVS:
                row = {"task": env_id, "sim": "physx_cuda", "obs_mode": obs_mode, "num_envs": n}
                if gpu:
                    row["steps_per_s"] = round(rate(env_id, obs_mode, n, "cuda", args), 1)
                else:
                    row["steps_per_s"] = "not measured: no GPU lent"
                rows.append(row)
    print(f"{'task':<16}{'sim':<12}{'obs':<7}{'envs':>6}  steps/s")
    for r in rows:
        print(
            f"{r['task']:<16}{r['sim']:<12}{r['obs_mode']:<7}{r['num_envs']:>6}  {r['steps_per_s']}"
        )
    path = write_results(
        "maniskill",
        {"args": vars(args), "load_average": os.getloadavg(), "rows": rows},
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
