"""``recat-rl collect``: record scripted-expert demonstrations of a Panda task to disk.

Attempt ``a`` (0, 1, 2, ...) runs the expert on the env seeded with ``seed + a``; a successful
attempt becomes the next episode (index 0, 1, ...; failures are skipped unless
``keep_failures``) and is written atomically with its attempt number, then the manifest is
updated (layout and crash safety: :mod:`recat_rl.data.episodes`). Rerunning the same command
on the same ``out`` resumes: finished episodes are kept, leftover partial folders are removed,
and the attempts continue after the last recorded one, so no episode is lost or duplicated.
A different task or env options for an existing ``out`` is an error.

``on_episode`` (a callable receiving the episode index after it is safely on disk) is the
documented hook for progress reporting and for tests that interrupt a collection.

Examples:
    >>> import tempfile
    >>> out = tempfile.mkdtemp()
    >>> collect(CollectConfig(task="count", episodes=1, out=out, image_size=16,
    ...                       render_images=False, progress=False))
    [0]
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
import tyro
from tensordict import TensorDictBase
from tqdm import tqdm

from recat_rl.data.episodes import (
    episode_dir,
    finished_episodes,
    merge_episodes,
    read_manifest,
    remove_partial,
    write_episode,
    write_manifest,
)
from recat_rl.envs import base_task, make_env, make_expert
from recat_rl.envs.registry import task_name

META = "attempt.json"


@dataclass
class CollectConfig:
    """Options of ``recat-rl collect``."""

    task: str = "count"
    """task: count, timer, recall, pick_place, or maniskill:<env id> (e.g. maniskill:RecatCount-v1)"""
    episodes: int = 50
    """number of episodes to have in ``out`` at the end"""
    out: str | None = None
    """dataset folder (created; resumed if it exists); default demos/<task>"""
    seed: int = 0
    """seed of attempt 0 (attempt a uses seed + a)"""
    image_size: int = 64
    """camera resolution (square)"""
    instruction: str | None = None
    """instruction (default: the task's default, e.g. two scoops)"""
    render_images: bool = True
    """render the cameras (False: zero images, fast)"""
    layout_seed: int | None = None
    """fix the scene (the same object positions in every episode, the task's cue aside)"""
    layout_jitter: float = 0.0
    """with layout_seed: move objects and the arm's start by up to this many metres (per seed)"""
    control_hz: float = 15.0
    """control rate (Hz; a divisor of 240)"""
    keep_failures: bool = False
    """also store episodes in which the expert failed"""
    progress: bool = True
    """show a progress bar"""


class ExpertPolicy:
    """A TorchRL policy callable that writes the scripted expert's next action."""

    def __init__(self, expert) -> None:
        self.expert = expert

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        return td.set("action", torch.from_numpy(self.expert.act()))


def _env_options(config: CollectConfig) -> dict:
    options = {"image_size": config.image_size, "render_images": config.render_images}
    if config.control_hz != 15.0:
        options["control_hz"] = config.control_hz
    if config.layout_jitter:
        options["layout_jitter"] = config.layout_jitter
    if config.instruction is not None:
        options["instruction"] = config.instruction
    if config.layout_seed is not None:
        options["layout_seed"] = config.layout_seed
    return options


def run_expert_episode(env, seed: int) -> TensorDictBase:
    """One expert rollout ``[T]`` (TED layout) on a single env from ``make_env``."""
    env.set_seed(seed)
    td = env.reset()
    task = base_task(env)
    policy = ExpertPolicy(make_expert(task, seed=seed))
    return env.rollout(
        task.max_steps, policy, tensordict=td, auto_reset=False, break_when_any_done=True
    )


def _compact(td: TensorDictBase, index: int) -> TensorDictBase:
    td = td.exclude(("next", "observation", "image"), ("next", "language_instruction"))
    td.set("episode", torch.full(td.shape, index, dtype=torch.long))
    return td


def _adopt_orphans(root: Path, manifest: dict) -> None:
    """Record episode folders that reached disk but not the manifest (crash in between)."""
    known = {e["index"] for e in manifest["episodes"]}
    for index in finished_episodes(root):
        if index not in known:
            meta = json.loads((episode_dir(root, index) / META).read_text())
            manifest["episodes"].append(meta)
    manifest["episodes"].sort(key=lambda e: e["index"])
    attempts = [e["attempt"] for e in manifest["episodes"]] + manifest["failed_attempts"]
    manifest["next_attempt"] = max([manifest["next_attempt"], *(a + 1 for a in attempts)])


def collect(config: CollectConfig, on_episode: Callable[[int], None] | None = None) -> list[int]:
    """Collect until ``config.out`` holds ``config.episodes`` episodes; return their indices."""
    if config.episodes < 1:
        raise ValueError(f"episodes: expected a positive int, got {config.episodes}")
    task = task_name(config.task)
    root = Path(config.out or f"demos/{task}")
    root.mkdir(parents=True, exist_ok=True)
    options = _env_options(config)
    header = {"task": task, "options": options, "seed": config.seed}
    manifest = read_manifest(root)
    if manifest is None:
        manifest = {**header, "episodes": [], "failed_attempts": [], "next_attempt": 0}
    elif {k: manifest[k] for k in header} != header:
        raise ValueError(
            f"out: {root} holds a dataset of {json.dumps({k: manifest[k] for k in header})}, "
            f"not {json.dumps(header)}; use another folder"
        )
    remove_partial(root)
    _adopt_orphans(root, manifest)
    write_manifest(root, manifest)
    env = make_env(task, **options)
    bar = tqdm(
        total=config.episodes,
        initial=len(manifest["episodes"]),
        disable=not config.progress,
        desc=f"collect {task}",
        unit="ep",
    )
    try:
        while len(manifest["episodes"]) < config.episodes:
            attempt = manifest["next_attempt"]
            td = run_expert_episode(env, config.seed + attempt)
            success = bool(td["next", "success"][-1].item())
            if success or config.keep_failures:
                index = len(manifest["episodes"])
                meta = {
                    "index": index,
                    "attempt": attempt,
                    "seed": config.seed + attempt,
                    "steps": td.shape[0],
                    "success": success,
                }
                write_episode(root, index, _compact(td, index), meta={META: meta})
                manifest["episodes"].append(meta)
            else:
                index = None
                manifest["failed_attempts"].append(attempt)
            manifest["next_attempt"] = attempt + 1
            write_manifest(root, manifest)
            if index is not None:
                bar.update(1)
                if on_episode is not None:
                    on_episode(index)
    finally:
        bar.close()
        env.close()
    indices = finished_episodes(root)
    merge_episodes(root, indices)
    return indices


def main(argv: list[str]) -> int:
    """Entry point of ``recat-rl collect``."""
    config = tyro.cli(CollectConfig, args=argv, prog="recat-rl collect")
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # keep the progress bar readable
    indices = collect(config)
    out = config.out or f"demos/{task_name(config.task)}"
    print(f"{len(indices)} episodes in {os.path.abspath(out)}")
    return 0
