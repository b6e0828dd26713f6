"""How much history each memory task asks for: lookup policies with windows of frames.

A :class:`~recat_rl.envs.probes.HistoryLookupPolicy` plays the expert's recorded action whose
window of frames (``window`` frames ``stride`` steps apart, the short-history baseline's view)
matches the current one. In a scene that repeats a demonstration exactly, it succeeds where its
window tells the task's decision points apart (after scoop 1 or scoop 2; early or late in a
wait; on the plate for one start or another) and fails where it does not. So each row answers:
*does a policy with this window have what the task's decision needs?* A task measures memory
against the short-history baseline only where the lookup over that baseline's window fails.
With the experts' random timing (``timing="random"``, each cycle's speed drawn anew) two cycles
differ in speed, and a window of consecutive frames can tell them apart by that alone, which a
learned policy cannot use (speed is not tied to the count); with ``timing="fixed"``
(``timing_noise=0``, every duration nominal) only what the window reaches back to can.

Per task, at the quick table's rate (5 Hz, 32 px, the quick table's instructions: three scoops,
the held 8 s wait, the held sponge) and at the tasks' own 15 Hz, three windows: one frame (the
memoryless policy), the short-history baseline's (8 frames, stride 10 at 15 Hz, 3 at 5 Hz: its
window kept in seconds, as :meth:`~recat_rl.study.StudyConfig.policy_config` does), and a stride
of 1. Scenes: the nominal scene of reset seeds 0, 1, 2 (no jitter; with fixed timing seed 0
alone, as the seeds then give the same episode), a demonstration and a rollout from each; for
recall the demonstrations of two start positions with the same plate, both replayed (the
lookup's first match is the first start's, so the second start is the test).

Writes ``benchmarks/results/memory_demand.json`` and prints a table (about nine minutes)::

    python benchmarks/memory_demand.py
"""

from __future__ import annotations

import argparse
import time

from _common import write_results
from recat_rl.envs.count import CountEnv
from recat_rl.envs.probes import HistoryLookupPolicy, expert_trajectory
from recat_rl.envs.recall import RecallEnv
from recat_rl.envs.timer import TimerEnv
from recat_rl.study import PROFILES, REFERENCE_HZ, StudyConfig

PLATE = (0.5, -0.15)
STARTS = ((0.42, 0.15), (0.6, 0.2))
"""recall's two start positions (0.19 m apart) around one plate"""


def windows(hz: float) -> dict[str, tuple[int, int]]:
    """``name -> (window, stride)`` at control rate ``hz``."""
    config = StudyConfig(control_hz=hz).policy_config("short_history").memory
    return {
        "memoryless": (1, 1),
        "short_history": (config.history_window, config.history_stride),
        "stride_1": (config.history_window, 1),
    }


def scenes(task: str) -> list[dict]:
    """The reset options of the demonstrations, each also replayed (module docstring)."""
    if task == "recall":
        return [{"start_xy": s, "plate_xy": PLATE} for s in STARTS]
    instructions = PROFILES["quick"].instructions
    return [{"instruction": instructions[task][0]} if task in instructions else {}]


def run(task: str, hz: float, seeds: list[int], timing_noise: float) -> list[dict]:
    env = {"count": CountEnv, "timer": TimerEnv, "recall": RecallEnv}[task](
        image_size=32, control_hz=hz, layout_seed=0
    )
    rows: dict[str, list[bool]] = {name: [] for name in windows(hz)}
    lengths = []
    for seed in seeds:
        demos = [expert_trajectory(env, seed, o, timing_noise=timing_noise) for o in scenes(task)]
        lengths += [len(d.actions) for d in demos]
        for name, (window, stride) in windows(hz).items():
            policy = HistoryLookupPolicy(demos, window=window, stride=stride)
            for demo, options in zip(demos, scenes(task), strict=True):
                info = policy.rollout(env, seed, options, len(demo.actions) + 30)[-1]
                rows[name].append(bool(info["success"]))
    env.close()
    out = []
    for name, (window, stride) in windows(hz).items():
        ok = rows[name]
        out.append(
            {
                "task": task,
                "control_hz": hz,
                "timing": "random" if timing_noise else "fixed",
                "lookup": name,
                "window": window,
                "stride": stride,
                "window_s": (window - 1) * stride / hz,
                "rollouts": len(ok),
                "successes": sum(ok),
                "success": sum(ok) / len(ok),
            }
        )
    print(
        f"{task} at {hz:g} Hz: expert episodes of {min(lengths)}-{max(lengths)} steps", flush=True
    )
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--name", default="memory_demand")
    args = p.parse_args()
    start, rows = time.perf_counter(), []
    study_hz = PROFILES["quick"].control_hz
    for hz in (study_hz, REFERENCE_HZ):
        for task in ("count", "timer", "recall"):
            rows += run(task, hz, list(range(args.seeds)), 0.15)
            rows += run(task, hz, [0], 0.0)
    path = write_results(
        args.name,
        {
            "command": "python benchmarks/memory_demand.py",
            "instructions": PROFILES["quick"].instructions,
            "recall_starts": STARTS,
            "recall_plate": PLATE,
            "rows": rows,
            "wall_s": time.perf_counter() - start,
        },
    )
    print("| task | Hz | timing | lookup | window (s) | success |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['task']} | {r['control_hz']:g} | {r['timing']} "
            f"| {r['lookup']} ({r['window']} x {r['stride']}) "
            f"| {r['window_s']:.1f} | {r['successes']}/{r['rollouts']} |"
        )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
