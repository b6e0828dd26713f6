"""``recat-rl collect``: record scripted-expert demonstrations of a Panda task to disk.

Attempt ``a`` (0, 1, 2, ...) runs the expert on the env seeded with ``seed + a``; a successful
attempt becomes the next episode (index 0, 1, ...; failures are skipped unless
``keep_failures``) and is written atomically with its attempt number, then the manifest is
updated (layout and crash safety: :mod:`recat_rl.data.episodes`). Rerunning the same command
on the same ``out`` resumes: finished episodes are kept, leftover partial folders are removed,
and the attempts continue after the last recorded one, so no episode is lost or duplicated.
A different task, env options or instructions for an existing ``out`` is an error.

``instructions`` (``--instructions A B C``) varies the instruction over the episodes: episode
``i`` is reset with ``options={"instruction": instructions[i % n]}`` (the expert and the success
check follow it), so the dataset holds the variants in turn; ``instruction`` is the one-item
case (every episode, as the env's default instruction). Each episode's entry in the manifest
(and its ``attempt.json``) records the instruction it was collected with, and its rows carry the
text under ``"language_instruction"``, the key the policies read.

Every option is checked (the env is built) before anything is written, so a refused command
leaves ``out`` as it was. One ``collect`` at a time writes to a folder: a second one is refused
(``out/.collect.lock``); appends hold the dataset lock, so readers (``recat-rl train``,
:func:`~recat_rl.data.load_demonstrations`) may run meanwhile. A damaged episode (a truncated
or missing file, see :func:`~recat_rl.data.episodes.check_storage`) is refused by name;
``repair=True`` (``--repair``) re-records it from its recorded seed (the expert and the
simulation are deterministic, so the episode comes back as it was). Before each episode the
free disk space is checked against the previous episode's size (a full disk would otherwise
kill the process with SIGBUS while writing the memory-mapped files).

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
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import filelock
import torch
import tyro
from tensordict import TensorDictBase
from tqdm import tqdm

from recat_rl.data.episodes import (
    REPAIR_HINT,
    DamagedDataError,
    damaged_episodes,
    dataset_lock,
    episode_dir,
    finished_episodes,
    merged_storage,
    read_manifest,
    remove_episode,
    remove_partial,
    require_free_space,
    write_episode,
    write_manifest,
)
from recat_rl.envs import base_task, make_env, make_expert
from recat_rl.envs.registry import is_maniskill, task_name
from recat_rl.keys import INSTRUCTION
from recat_rl.logs import quiet_torchrl

META = "attempt.json"
COLLECT_LOCK = ".collect.lock"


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
    """instruction of every episode (default: the task's default, e.g. two scoops)"""
    instructions: tuple[str, ...] = ()
    """several instructions: episode i gets instructions[i % n] (not with ``instruction``)"""
    render_images: bool = True
    """render the cameras (False: zero images, fast)"""
    layout_seed: int | None = None
    """fix the scene (the same object positions in every episode, the task's cue aside)"""
    layout_jitter: float = 0.0
    """with layout_seed: move objects and the arm's start by up to this many metres (per seed)"""
    cue_slots: int | None = None
    """with layout_seed: the memory cue (recall's start) at one of this many places (None: anywhere)"""
    control_hz: float = 15.0
    """control rate (Hz; a divisor of 240)"""
    keep_failures: bool = False
    """also store episodes in which the expert failed"""
    progress: bool = True
    """show a progress bar"""
    repair: bool = False
    """re-collect damaged episodes (same index, same seed) instead of refusing the folder"""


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
    if config.cue_slots is not None:
        options["cue_slots"] = config.cue_slots
    return options


def _check_instructions(config: CollectConfig) -> tuple[str, ...]:
    """``config.instructions`` as a tuple of non-empty strings (``()``: the env's instruction)."""
    items = config.instructions
    if isinstance(items, str) or not all(isinstance(i, str) and i.strip() for i in items):
        raise ValueError(f"instructions: expected a tuple of non-empty strings, got {items!r}")
    if items and config.instruction is not None:
        raise ValueError(
            "instruction: given together with instructions; use instructions alone (one "
            "instruction is instructions=(text,), or instruction=text)"
        )
    return tuple(items)


def run_expert_episode(env, seed: int, instruction: str | None = None) -> TensorDictBase:
    """One expert rollout ``[T]`` (TED layout) on a single env from ``make_env``, with
    ``instruction`` for this episode (``None``: the env's)."""
    env.set_seed(seed)
    td = env.reset(options={"instruction": instruction}) if instruction else env.reset()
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
            path = episode_dir(root, index) / META
            try:
                meta = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError) as err:
                raise DamagedDataError(f"{path}: unreadable ({err}); {REPAIR_HINT}") from err
            manifest["episodes"].append(meta)
    manifest["episodes"].sort(key=lambda e: e["index"])
    attempts = [e["attempt"] for e in manifest["episodes"]] + manifest["failed_attempts"]
    manifest["next_attempt"] = max([manifest["next_attempt"], *(a + 1 for a in attempts)])


def _rerecord(root: Path, env, entry: dict) -> None:
    """Replace episode ``entry["index"]`` by a new run of its attempt (same seed and
    instruction)."""
    td = run_expert_episode(env, entry["seed"], entry.get("instruction"))
    if td.shape[0] != entry["steps"]:
        raise ValueError(
            f"episode {entry['index']}: re-collected with {td.shape[0]} steps, the manifest "
            f"records {entry['steps']}; the task is not deterministic for seed {entry['seed']}"
        )
    with dataset_lock(root):
        remove_episode(root, entry["index"])
        write_episode(root, entry["index"], _compact(td, entry["index"]), {META: entry})


@quiet_torchrl()  # TorchRL's INFO line per episode storage would break the progress bar
def collect(config: CollectConfig, on_episode: Callable[[int], None] | None = None) -> list[int]:
    """Collect until ``config.out`` holds ``config.episodes`` episodes; return their indices."""
    if isinstance(config.episodes, bool) or not isinstance(config.episodes, int):
        raise ValueError(f"episodes: expected a positive int, got {config.episodes!r}")
    if config.episodes < 1:
        raise ValueError(f"episodes: expected a positive int, got {config.episodes}")
    task = task_name(config.task)
    root = Path(config.out or f"demos/{task}")
    options = _env_options(config)
    header = {"task": task, "options": options, "seed": config.seed}
    instructions = _check_instructions(config)
    if instructions and is_maniskill(task):
        raise ValueError(
            f"instructions: {task} takes its instruction when built (use instruction); "
            "instructions that change per episode need a Panda task"
        )
    if instructions:  # absent from the header of a dataset of one instruction (as before)
        header["instructions"] = list(instructions)
    manifest = read_manifest(root)
    recorded = None if manifest is None else {k: manifest.get(k) for k in header}
    if manifest is not None and "instructions" in manifest:
        recorded["instructions"] = manifest["instructions"]
    if recorded is not None and recorded != header:
        raise ValueError(
            f"out: {root} holds a dataset of {json.dumps(recorded)}, "
            f"not {json.dumps(header)}; use another folder"
        )
    env = make_env(task, **options)  # checks every env option before anything is written
    try:
        for text in instructions:  # and every instruction (a ValueError naming it)
            base_task(env).parse_instruction(text)
        root.mkdir(parents=True, exist_ok=True)
        try:
            with dataset_lock(root, COLLECT_LOCK).acquire(timeout=0):
                return _collect(root, config, header, env, on_episode)
        except filelock.Timeout:
            raise ValueError(
                f"out: another `recat-rl collect` is writing to {root} (it holds "
                f"{root / COLLECT_LOCK}); wait for it to finish, or use another folder"
            ) from None
    finally:
        env.close()


def _collect(root: Path, config: CollectConfig, header: dict, env, on_episode) -> list[int]:
    manifest = read_manifest(root)  # again: the lock holder before us may have written one
    if manifest is None:
        manifest = {**header, "episodes": [], "failed_attempts": [], "next_attempt": 0}
    with dataset_lock(root):
        remove_partial(root)
        _adopt_orphans(root, manifest)
        write_manifest(root, manifest)
    damaged = damaged_episodes(root)
    if damaged and not config.repair:
        lines = "; ".join(f"episode {i}: {why}" for i, why in damaged.items())
        raise DamagedDataError(f"out: {root} has damaged episodes ({lines}); {REPAIR_HINT}")
    entries = {e["index"]: e for e in manifest["episodes"]}
    for index in sorted(damaged):
        _rerecord(root, env, entries[index])
    bar = tqdm(
        total=config.episodes,
        initial=len(manifest["episodes"]),
        disable=not config.progress,
        desc=f"collect {task_name(config.task)}",
        unit="ep",
    )
    needed = 0
    try:
        while len(manifest["episodes"]) < config.episodes:
            require_free_space(root, 2 * needed, "the next episode")  # and its buffer copy
            attempt = manifest["next_attempt"]
            meta = {"index": len(manifest["episodes"]), "attempt": attempt}
            meta["seed"] = config.seed + attempt
            cycle = header.get("instructions")
            td = run_expert_episode(env, meta["seed"], cycle and cycle[meta["index"] % len(cycle)])
            meta["instruction"] = str(td[0].get_non_tensor(INSTRUCTION))
            success = bool(td["next", "success"][-1].item())
            needed = td.bytes()
            if success or config.keep_failures:
                meta.update(steps=td.shape[0], success=success)
                with dataset_lock(root):
                    write_episode(root, meta["index"], _compact(td, meta["index"]), {META: meta})
                    manifest["episodes"].append(meta)
                    manifest["next_attempt"] = attempt + 1
                    write_manifest(root, manifest)
                bar.update(1)
                if on_episode is not None:
                    on_episode(meta["index"])
            else:
                with dataset_lock(root):
                    manifest["failed_attempts"].append(attempt)
                    manifest["next_attempt"] = attempt + 1
                    write_manifest(root, manifest)
    finally:
        bar.close()
    merged_storage(root)  # build the merged buffer now rather than in the first reader
    return finished_episodes(root)


def main(argv: list[str]) -> int:
    """Entry point of ``recat-rl collect``."""
    config = tyro.cli(CollectConfig, args=argv, prog="recat-rl collect")
    indices = collect(config)
    out = config.out or f"demos/{task_name(config.task)}"
    print(f"{len(indices)} episodes in {os.path.abspath(out)}")
    return 0
