"""Benchmark of the PyBullet Panda tasks on CPU: steps/s, expert success, collection speed.

For each task (count, timer, recall, pick_place):

* steps/s of the gymnasium env driven by its scripted expert, with rendering (both cameras at
  ``--image-size``, default 64x64, TinyRenderer) and without (``render_images=False``), over
  ``--steps`` steps (episodes restart as needed; resets included);
* expert success over ``--episodes`` episodes (default 50, seeds 0..N-1, no rendering: the
  expert uses privileged state, and rendering does not change the physics), with the episode
  length (mean / std / min / max) and the task's stage counts, at the task's defaults (15 Hz,
  fully random scenes) and in the env options of the study (``expert_study``:
  ``StudyConfig().env_options(task)``, the demo's 5 Hz, jittered scenes, count without the
  flower);
* seconds per demonstration of ``recat_rl.data.collect`` (TorchRL env, rendering on, writing the
  memmap episode) over ``--collect-episodes`` episodes, and the implied minutes for 50.

Writes ``benchmarks/results/envs.json`` and prints a table.

    python benchmarks/envs.py                      # ~5 minutes on 2 cores
    python benchmarks/envs.py --episodes 10        # quicker, fewer expert episodes

On a machine shared with other jobs the rates drop; the recorded load average tells.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

from _common import write_results
from recat_rl.data.collect import CollectConfig, collect
from recat_rl.envs.count import CountEnv
from recat_rl.envs.experts import make_expert
from recat_rl.envs.pick_place import PickPlaceEnv
from recat_rl.envs.probes import expert_trajectory
from recat_rl.envs.recall import RecallEnv
from recat_rl.envs.timer import TimerEnv
from recat_rl.study import StudyConfig

ENVS = {"count": CountEnv, "timer": TimerEnv, "recall": RecallEnv, "pick_place": PickPlaceEnv}
STAGES = {
    "count": ["tool_down", "flower_planted", "plant_flower"],
    "timer": ["pot_on_stove", "wait_early", "wait_late", "wait_ok", "pepper_in_pot"],
    "recall": ["on_plate", "returned_right", "returned_wrong"],
    "pick_place": ["grasped", "placed"],
}


def steps_per_second(cls, steps: int, **options) -> float:
    env = cls(**options)
    done, seed, start = 0, 0, time.perf_counter()
    while done < steps:
        env.reset(seed=seed)
        expert = make_expert(env, seed=seed)
        for _ in range(env.max_steps):
            *_, terminated, truncated, _ = env.step(expert.act())
            done += 1
            if terminated or truncated or done >= steps:
                break
        seed += 1
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def expert_success(task: str, cls, episodes: int, **options) -> dict:
    env = cls(render_images=False, **options)
    lengths, finals = [], []
    for seed in range(episodes):
        traj = expert_trajectory(env, seed)
        lengths.append(len(traj.actions))
        finals.append(traj.infos[-1])
    env.close()
    out = {
        "episodes": episodes,
        "success": sum(bool(f["success"]) for f in finals) / episodes,
        "length_mean": statistics.mean(lengths),
        "length_std": statistics.pstdev(lengths),
        "length_min": min(lengths),
        "length_max": max(lengths),
        "stage_counts": {k: sum(bool(f[k]) for f in finals) for k in STAGES[task]},
    }
    if task == "count":
        out["scoops"] = {str(n): sum(f["scoops"] == n for f in finals) for n in range(6)}
    if task == "timer":
        out["wait_s_mean"] = statistics.mean(f["wait_s"] for f in finals)
        out["wait_s_std"] = statistics.pstdev(f["wait_s"] for f in finals)
    if task == "recall":
        out["return_error_max_m"] = max(f["return_error"] for f in finals)
    return out


def study_options(task: str) -> dict:
    """The study's env options of ``task`` but the image size (the expert runs unrendered)."""
    options = StudyConfig().env_options(task)
    options.pop("image_size")
    return options


def collect_seconds(task: str, episodes: int, image_size: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        config = CollectConfig(
            task=task, episodes=episodes, out=out, image_size=image_size, progress=False
        )
        start = time.perf_counter()
        collect(config)
        return (time.perf_counter() - start) / episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50, help="expert episodes per task")
    parser.add_argument("--steps", type=int, default=600, help="steps per steps/s measurement")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--collect-episodes", type=int, default=3)
    args = parser.parse_args()
    results = {}
    for task, cls in ENVS.items():
        row = {
            "steps_per_s_render": steps_per_second(cls, args.steps, image_size=args.image_size),
            "steps_per_s_no_render": steps_per_second(cls, args.steps, render_images=False),
            "expert": expert_success(task, cls, args.episodes),
            "expert_study": expert_success(task, cls, args.episodes, **study_options(task)),
            "collect_s_per_episode": collect_seconds(task, args.collect_episodes, args.image_size),
        }
        row["collect_50_min"] = 50 * row["collect_s_per_episode"] / 60
        results[task] = row
        print(f"{task}: done", flush=True)
    payload = {
        "config": vars(args),
        "load_average": os.getloadavg(),
        "control_hz": 15,
        "study_options": {task: study_options(task) for task in ENVS},
        "cameras": ["side", "wrist"],
        "tasks": results,
    }
    path = write_results("envs", payload)
    header = (
        f"{'task':<11}{'steps/s render':>15}{'steps/s no-render':>18}{'expert success':>16}"
        f"{'ep len':>12}{'s/demo':>8}{'50 demos':>10}{'study expert':>14}{'ep len':>9}"
    )
    print(header)
    for task, r in results.items():
        e = r["expert"]
        print(
            f"{task:<11}{r['steps_per_s_render']:>15.0f}{r['steps_per_s_no_render']:>18.0f}"
            f"{e['success']:>15.0%} {e['length_mean']:>7.0f}+-{e['length_std']:<3.0f}"
            f"{r['collect_s_per_episode']:>8.1f}{r['collect_50_min']:>8.1f} min"
            f"{r['expert_study']['success']:>13.0%} {r['expert_study']['length_mean']:>8.0f}"
        )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
