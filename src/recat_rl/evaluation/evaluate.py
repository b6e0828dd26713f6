"""``evaluate``: rollouts on several tasks, then every evaluation artefact under one folder.

Layout of ``out_dir``:

- ``eval_info.json``: per-episode list and aggregated block
  (schema: :mod:`recat_rl.evaluation.report`);
- ``eval.md``: the stage-wise table (the paper's ``tab:steps``) and the summary table (success
  with Wilson intervals, parameters, peak memory, latency / rate, SPARC); for a task evaluated
  on several ``instructions``, its stage-wise table per instruction
  (:func:`~recat_rl.evaluation.report.instruction_table`);
- ``stages.png``: the stage-wise bar plot;
- ``videos/<task>_episode<NNN>.mp4``: the first ``videos`` episodes of each task, at the
  control rate, from the render camera at ``video_size`` px (on ManiSkill: the side camera),
  with the instruction, the step, the stage reached and the count so far drawn on every frame
  (:func:`~recat_rl.evaluation.media.write_episode_video`). Only these episodes render it.

Examples:
    >>> import json, tempfile
    >>> from recat_rl.evaluation.expert import ExpertPolicy
    >>> out = tempfile.mkdtemp()
    >>> agg = evaluate(ExpertPolicy(), "pick_place", episodes=1, num_envs=1, out_dir=out,
    ...                videos=0, max_steps=2, env_options={"image_size": 16})
    >>> agg["tasks"]["pick_place"]["episodes"], sorted(os.listdir(out))
    (1, ['eval.md', 'eval_info.json', 'stages.png'])
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from recat_rl.evaluation.media import plot_stages, write_episode_video
from recat_rl.evaluation.report import (
    aggregate,
    instruction_table,
    markdown_table,
    summary_table,
    write_eval_info,
)
from recat_rl.evaluation.rollout import EpisodeResult, control_hz, run_episodes


def evaluate(
    policy: Any,
    tasks: str | Sequence[str],
    *,
    episodes: int = 20,
    num_envs: int = 4,
    seed: int = 0,
    out_dir: str | os.PathLike,
    videos: int = 2,
    video_size: int = 256,
    name: str | None = None,
    env_options: dict[str, Any] | None = None,
    max_steps: int | None = None,
    serial: bool = False,
    instructions: Mapping[str, Sequence[str]] | None = None,
) -> dict[str, Any]:
    """Evaluate ``policy`` on each task, write the artefacts (module docstring); return the
    aggregated block (as :func:`~recat_rl.evaluation.report.aggregate`).

    ``name`` labels the method in the tables (default: the policy's class name);
    ``instructions`` maps a task to the instructions its episodes cycle through (a task not
    named: the env's instruction); the other arguments go to
    :func:`~recat_rl.evaluation.rollout.run_episodes` for every task.
    """
    task_list = [tasks] if isinstance(tasks, str) else list(tasks)
    if not task_list or len(set(task_list)) != len(task_list):
        raise ValueError(f"tasks: expected one or more distinct task names, got {tasks!r}")
    unknown = sorted(set(instructions or {}) - set(task_list))
    if unknown:
        raise ValueError(f"instructions: tasks {unknown} are not evaluated (tasks: {task_list})")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results: list[EpisodeResult] = []
    for task in task_list:
        runs = run_episodes(
            policy,
            task,
            episodes=episodes,
            num_envs=num_envs,
            seed=seed,
            env_options=env_options,
            record_video=min(videos, episodes),
            video_size=video_size,
            max_steps=max_steps,
            serial=serial,
            instructions=(instructions or {}).get(task),
        )
        for r in runs:
            if r.frames is not None:
                path = out / "videos" / f"{r.task}_episode{r.episode:03d}.mp4"
                write_episode_video(r, path, control_hz(env_options or {}, task))
                r.video = str(path.relative_to(out))
                r.frames = r.frame_stages = None
        results += runs
    aggregated = aggregate(results, policy=policy)
    method = {name or type(policy).__name__: aggregated}
    write_eval_info(out / "eval_info.json", results, aggregated)
    per_instruction = instruction_table(method)
    (out / "eval.md").write_text(
        "## Stage-wise outcomes\n\n"
        + markdown_table(method)
        + (f"\n\n## Per instruction\n\n{per_instruction}" if per_instruction else "")
        + "\n\n## Summary\n\n"
        + summary_table(method)
        + "\n"
    )
    plot_stages(method, out / "stages.png")
    return aggregated
