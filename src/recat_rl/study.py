"""Comparative studies: the same demonstrations, seeds and recipe for every method and task.

:func:`run_study` is the protocol behind ``recat-rl demo`` and ``recat-rl bench table``:

1. for every task, collect ``demos`` expert demonstrations once (``<out>/<task>/demos``);
2. for every method (a name of :data:`recat_rl.training.methods.METHODS`: ReCAT, its
   baselines and ablations as :class:`~recat_rl.modules.configuration.PolicyConfig` overrides),
   train one policy per task with the same recipe and seed (``<out>/<task>/<method>``; the
   paper trains one policy per task and configuration), ``train_workers`` trainings at once
   from one queue over every task (:func:`train_runs`);
3. evaluate it on ``episodes`` held-out starts (reset seeds ``EVAL_SEED + i``, see
   :data:`EVAL_SEED`; the demonstrations use seeds from ``seed`` on, far below) in the same
   scene distribution as the demos; :func:`study_seeds` lists both. A task given several
   ``instructions`` (e.g. one, two and three scoops) has one policy per method trained on all
   of them: demonstration ``i`` and evaluation rollout ``i`` get ``instructions[i % n]``, and
   the tables add its stage-wise table per instruction
   (:func:`~recat_rl.evaluation.report.instruction_table`);
4. write ``<out>/table.md`` (the paper's stage-wise table, the summary table with Wilson
   intervals, parameters, peak memory, latency and SPARC) and ``<out>/table.json``; then
   ``comparison.png`` and ``side_by_side_<task>.mp4`` next to them, linked from ``table.md``
   (:func:`~recat_rl.evaluation.report.write_study_media`), and print where they are and the
   verdict.

Everything resumes: collection continues, a finished training run is reused, an unfinished one
resumes from its checkpoint, a finished evaluation (its ``eval_info.json``) is read back; a run
trained with another policy than the study asks for (e.g. another ``execute``) is refused
before any work (:func:`check_trained_as_asked`). The
wall time adds up over invocations: ``<out>/wall_s.json`` holds the seconds spent so far
(rewritten after every stage), so ``table.json``'s ``wall_time.total_s`` of a resumed or
re-run study is the whole study's, and ``this_invocation_s`` the last call's.

``layout_seed`` (default 0) gives each task a nominal scene and ``layout_jitter`` (default 3 cm)
a narrow distribution around it (see :class:`~recat_rl.envs.base.PandaTaskEnv`): every reset
seed moves each object and the arm's start by up to 3 cm, and the memory cue (recall's start)
takes one of ``cue_slots`` (default 3) places, so that every evaluation rollout starts from a
state no demonstration started from and a small CPU budget is still spent on what the comparison
is about (what the policy must remember, not visual generalisation over whole tables).
``layout_seed=None`` randomises the whole scene, the paper's protocol. ``control_hz`` (default
5 Hz: a third of the actions of the 15 Hz default, each held three times as long) and
``instructions`` (default: ``count`` without the flower stage,
:data:`~recat_rl.envs.count.SHORT_INSTRUCTION`, three scoops in the demo and the quick table,
:data:`COUNT_INSTRUCTION`; ``timer`` starting with the pot gripped, waiting 8 s and taking the
pot off, :data:`TIMER_INSTRUCTION`; ``recall`` starting with the sponge gripped,
:data:`RECALL_INSTRUCTION`) are the CPU demo's shorter episodes; ``short_history``'s stride is
given at 15 Hz and rescaled to ``control_hz`` so its window keeps its length in seconds.

Examples:
    >>> cfg = StudyConfig(tasks=("count",), methods=("recat", "no_memory"))
    >>> cfg.runs()
    [('count', 'recat'), ('count', 'no_memory')]
    >>> cfg.env_options("count")["control_hz"]
    5.0
    >>> cfg.policy_config("short_history").memory.history_stride
    3
    >>> INSTRUCTION_PROFILES["full"].episode_instructions("timer")[0]
    'put the pot on the stove, wait six seconds, then put the pepper in the pot'
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import Any

import torch

from recat_rl.data.collect import CollectConfig, collect
from recat_rl.data.episodes import read_manifest
from recat_rl.envs import TASKS
from recat_rl.envs.count import SHORT_INSTRUCTION, CountEnv
from recat_rl.envs.recall import RecallEnv
from recat_rl.envs.timer import TimerEnv
from recat_rl.evaluation.evaluate import evaluate
from recat_rl.evaluation.report import (
    combine_tasks,
    instruction_table,
    markdown_table,
    summary_table,
    write_study_media,
)
from recat_rl.files import write_atomic, write_json_atomic, write_text_atomic
from recat_rl.logs import machine
from recat_rl.modules.configuration import DecoderConfig, EncoderConfig, PolicyConfig
from recat_rl.training.checkpoint import latest_checkpoint, load_checkpoint
from recat_rl.training.config import TrainConfig
from recat_rl.training.imitation import ImitationConfig, load_policy, train
from recat_rl.training.methods import method_config
from recat_rl.workers import worker_pool

EVAL_SEED = 10_000
"""reset seed of evaluation rollout 0 (rollout i uses ``EVAL_SEED + i``)"""
VALIDATION_SEED = 20_000
"""reset seed of validation rollout 0: settings such as :attr:`StudyConfig.execute` are chosen
on rollouts from ``VALIDATION_SEED + i``, apart from the demonstrations and from the
evaluation's seeds (``benchmarks/execute_horizon.py``)"""
REFERENCE_HZ = 15.0
"""the control rate at which the methods' step counts (``history_stride``) are given"""
COUNT_INSTRUCTION = CountEnv.make_instruction(3, flower=False)
"""the CPU studies' count (the demo's and the quick table's): three scoops, then the scoop put
down. A policy that cannot tell its decisions over the pot apart and scoops again with
probability ``p`` ends after exactly N scoops with probability ``p^(N-1) (1 - p)``: at most 1/4
for two scoops, at most 4/27 (14.8%, at ``p = 2/3``) for three. With two, the memoryless
policy's ceiling lay above the demo's 20% target for it (it reached 15-40% over three seeds),
and the short history's 4.2 s window held the count (``benchmarks/memory_demand.py``; it
reached 45% in one quick table, ``table_seed1.json``); with three, a guess stays under both
targets (20% and 30%), and a lookup over that window no longer counts them with the experts'
timing fixed."""
TIMER_INSTRUCTION = TimerEnv.make_instruction(8, take_off=True, held=True)
"""the CPU studies' timer: the episode starts with the pot gripped where it rests; a wait of
8 s, longer than the short-history baseline's window (8 frames 1/3 s apart at 5 Hz, 4.2 s), as
the paper's 30 s wait is longer than its; then the pot taken off the stove where it stands, not
a second pick-and-place of a small object (with the first pick, 9 of the quick table's 20
ReCAT rollouts at 0de34f4 went to the stove without the pot)"""
RECALL_INSTRUCTION = RecallEnv.make_instruction(held=True)
"""the CPU studies' recall: the episode starts with the sponge gripped where it rests, so that
what a small policy has to learn is where to bring it back, not to find a small object at one
of three places in a 32-pixel view (with the first pick, every method of the quick table got
the sponge onto the plate in only 40-45% of its rollouts)"""


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Train and evaluate ``methods`` on ``tasks`` with shared demonstrations and seeds."""

    out: str = "runs/table"
    """run folder"""
    tasks: tuple[str, ...] = ("count", "timer", "recall")
    """tasks (count, timer, recall, pick_place)"""
    methods: tuple[str, ...] = ("recat", "no_memory")
    """methods (recat_rl.training.methods.METHODS)"""
    demos: int = 40
    """expert demonstrations per task"""
    layout_seed: int | None = 0
    """nominal scene (None: fully random scenes, the paper's protocol)"""
    layout_jitter: float = 0.03
    """with layout_seed: per-seed jitter (m) of every object but the memory cue and of the arm start"""
    cue_slots: int | None = 3
    """with layout_seed: the memory cue (recall's start) at one of this many places (None: anywhere)"""
    control_hz: float = 5.0
    """control rate of collection and evaluation (Hz, a divisor of 240)"""
    instructions: dict[str, tuple[str, ...]] = dataclasses.field(
        default_factory=lambda: {
            "count": (SHORT_INSTRUCTION,),
            "timer": (TIMER_INSTRUCTION,),
            "recall": (RECALL_INSTRUCTION,),
        }
    )
    """instructions per task (a task not named gets its default; several: demonstration and
    evaluation rollout i get instructions[i % n], one policy learns them all)"""
    preset: str = "tiny"
    """policy size: tiny (CPU), small or paper"""
    image_size: int = 32
    """camera resolution"""
    steps: int = 400
    """training steps per policy"""
    steps_by_task: dict[str, int] = dataclasses.field(default_factory=dict)
    """training steps of every method on the tasks named (over ``steps``), e.g. ``{"recall":
    4500}``: chosen per task on validation starts (``benchmarks/execute_horizon.py`` on the
    policies of two trainings)"""
    batch_size: int = 2
    """episodes per training batch"""
    decoder_steps: int | None = 64
    """chunks per episode in each loss (None: every step)"""
    lr: float = 1e-3
    episodes: int = 10
    """evaluation rollouts per task and method"""
    num_envs: int = 2
    """parallel evaluation envs"""
    max_steps: int | None = None
    """step limit of evaluation episodes (default: the task's)"""
    videos: int = 1
    """rollout videos per task and method"""
    seed: int = 0
    threads: int | None = None
    """torch intra-op threads of this process (None: torch's default; the CPU profiles use 1: a
    tiny-preset step at load 3-5 on 2 cores took 0.40 s with 1 thread and 4.3 s with 2)"""
    train_workers: int = 1
    """methods of a task trained at once, each in its own process (with ``threads`` threads):
    on 2 cores two 1-thread trainings side by side take the time of the longer one"""
    checkpoints: int = 4
    """checkpoints per training, every ``steps // checkpoints`` steps, all kept"""
    execute: int | None = None
    """k: actions executed from each sampled chunk before the next, for every method (None: the
    preset's, the paper's k=4); at most the chunk's horizon K=16"""
    execute_by_task: dict[str, int] = dataclasses.field(default_factory=dict)
    """k for the tasks named (over ``execute``), e.g. ``{"count": 16}``: chosen per task on
    validation starts (``benchmarks/execute_horizon.py``)"""

    def runs(self) -> list[tuple[str, str]]:
        """``(task, method)`` pairs in the order they run."""
        return [(task, method) for task in self.tasks for method in self.methods]

    def task_steps(self, task: str) -> int:
        """Training steps on ``task``: ``steps_by_task[task]``, else ``steps``.

        Examples:
            >>> StudyConfig(steps=3000, steps_by_task={"recall": 4500}).task_steps("count")
            3000
        """
        return self.steps_by_task.get(task, self.steps)

    def policy_config(self, method: str, task: str | None = None) -> PolicyConfig:
        """The method's policy (on ``task``); a short history keeps its window in seconds at
        ``control_hz``; ``execute_by_task[task]``, else ``execute`` (when given), sets every
        method's actions per chunk."""
        base = PolicyConfig(
            preset=self.preset,
            encoder=EncoderConfig(image_size=self.image_size),
            decoder=DecoderConfig(decoder_steps=self.decoder_steps),
        )
        cfg = method_config(method, base)
        stride = max(1, round(cfg.memory.history_stride * self.control_hz / REFERENCE_HZ))
        changes: dict[str, Any] = {"memory.history_stride": stride}
        execute = self.execute_by_task.get(task, self.execute) if task else self.execute
        if execute is not None:
            changes["decoder.execute"] = execute
        return cfg.override(changes)

    def env_options(self, task: str) -> dict[str, Any]:
        """The options of ``task``'s envs, the same in collection and evaluation."""
        options: dict[str, Any] = {"image_size": self.image_size, "control_hz": self.control_hz}
        if self.layout_seed is not None:
            options["layout_seed"] = self.layout_seed
            options["layout_jitter"] = self.layout_jitter
            if self.cue_slots is not None:
                options["cue_slots"] = self.cue_slots
        if len(self.instructions.get(task, ())) == 1:
            options["instruction"] = self.instructions[task][0]
        return options

    def episode_instructions(self, task: str) -> tuple[str, ...]:
        """The instructions ``task``'s episodes cycle through (``()``: one for all, in
        :meth:`env_options`)."""
        items = tuple(self.instructions.get(task, ()))
        return items if len(items) > 1 else ()


def study_seeds(cfg: StudyConfig, task: str) -> dict[str, list[int]]:
    """The reset seeds of ``task``'s demonstrations (``seed + attempt`` of each recorded
    episode, read from its manifest) and of its evaluation rollouts (``EVAL_SEED + i``)."""
    manifest = read_manifest(Path(cfg.out) / task / "demos")
    if manifest is None:
        raise FileNotFoundError(f"{cfg.out}/{task}/demos: no demonstrations collected")
    demos = sorted(cfg.seed + e["attempt"] for e in manifest["episodes"])
    return {"demonstration": demos, "evaluation": [EVAL_SEED + i for i in range(cfg.episodes)]}


def collect_demos(cfg: StudyConfig, task: str) -> Path:
    """Collect (or complete) ``task``'s demonstrations of the study; returns their folder."""
    data = Path(cfg.out) / task / "demos"
    options = cfg.env_options(task)
    collect(
        CollectConfig(
            task=task,
            episodes=cfg.demos,
            out=str(data),
            seed=cfg.seed,
            image_size=cfg.image_size,
            instruction=options.get("instruction"),
            instructions=cfg.episode_instructions(task),
            layout_seed=cfg.layout_seed,
            layout_jitter=options.get("layout_jitter", 0.0),
            cue_slots=options.get("cue_slots"),
            control_hz=cfg.control_hz,
        )
    )
    return data


def check_trained_as_asked(run: Path, policy: PolicyConfig) -> None:
    """Refuse to reuse the run folder ``run`` when its policy differs from ``policy`` in a field
    that ``policy`` sets (the fields left ``None``, given by the preset or the data at training,
    are not compared): a study rerun with other options over an old ``out`` would otherwise
    report the old policies under the new options. The ``ValueError`` names each field, the
    value trained and the value asked."""
    saved = json.loads((run / "run_config.json").read_text())["policy"]
    trained = PolicyConfig.from_dict(saved).flat_dict()
    differ = {
        k: (trained.get(k), v)
        for k, v in policy.flat_dict().items()
        if v is not None and trained.get(k) != v
    }
    if differ:
        fields = ", ".join(f"{k}: trained {a!r}, asked {b!r}" for k, (a, b) in differ.items())
        raise ValueError(
            f"{run}: trained with another policy than this study asks for ({fields}); give "
            "another --out, or remove the run to train it again"
        )


def _train(cfg: StudyConfig, task: str, method: str) -> None:
    data, run = Path(cfg.out) / task / "demos", Path(cfg.out) / task / method
    ckpt, steps = latest_checkpoint(run), cfg.task_steps(task)
    if ckpt is not None and load_checkpoint(ckpt).trainer_state["step"] >= steps:
        return  # finished earlier
    train(
        ImitationConfig(
            data=str(data),
            policy=cfg.policy_config(method, task),
            train=TrainConfig(
                steps=steps,
                batch_size=cfg.batch_size,
                lr=cfg.lr,
                warmup_steps=max(1, steps // 20),
                log_every=max(1, steps // 20),
                checkpoint_every=max(1, steps // cfg.checkpoints),
                keep_last=cfg.checkpoints + 1,  # + the last step's, when steps is no multiple
                out_dir=str(run),
                seed=cfg.seed,
            ),
            resume=ckpt is not None,
        )
    )


def _timed_train(cfg: StudyConfig, task: str, method: str) -> float:
    """:func:`_train` in this process (``threads`` torch threads); returns its wall time."""
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    t0 = time.perf_counter()
    _train(cfg, task, method)
    return time.perf_counter() - t0


def train_runs(cfg: StudyConfig, runs: list[tuple[str, str]]) -> dict[tuple[str, str], float]:
    """Train every ``(task, method)`` of ``runs`` on its task's demonstrations (collected
    before), ``train_workers`` at once, each in a spawned process, from one queue over all
    tasks: the longest runs (by their demonstrations' control steps times their training
    steps) go first, so that no core idles while one task's last training finishes. Returns
    each training's wall time. Each run is seeded on its own, so where and when it ran does not
    change its result."""
    if cfg.train_workers < 1:
        raise ValueError(f"train_workers: expected a positive int, got {cfg.train_workers}")
    out = Path(cfg.out)
    cost = {t: _demo_steps(out / t / "demos") * cfg.task_steps(t) for t, _ in runs}
    order = sorted(runs, key=lambda run: -cost[run[0]])  # stable
    if cfg.train_workers == 1 or len(order) == 1:
        return {(t, m): _timed_train(cfg, t, m) for t, m in order}
    with worker_pool(cfg.train_workers) as pool:
        futures = {(t, m): pool.submit(_timed_train, cfg, t, m) for t, m in order}
        return {run: futures[run].result() for run in runs}


def _demo_steps(data: Path) -> int:
    """The control steps of the demonstrations in ``data`` (its manifest; 0 without one)."""
    manifest = read_manifest(data)
    return 0 if manifest is None else sum(e["steps"] for e in manifest["episodes"])


def evaluate_checkpoint(
    cfg: StudyConfig, task: str, checkpoint: Path, out_dir: Path, name: str
) -> dict[str, Any]:
    """The study's evaluation of ``checkpoint`` (a run folder: its latest; or a step folder) on
    ``task``: ``cfg.episodes`` rollouts from the evaluation seeds, results under ``out_dir``
    (read back when they hold that many rollouts of ``task``). Returns the aggregated block."""
    info = out_dir / "eval_info.json"
    if info.exists():
        aggregated = json.loads(info.read_text())["aggregated"]
        if aggregated["tasks"].get(task, {}).get("episodes") == cfg.episodes:
            return aggregated  # evaluated earlier with the same protocol
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    policy = load_policy(checkpoint).to("cuda" if torch.cuda.is_available() else "cpu")
    cycle = cfg.episode_instructions(task)
    return evaluate(
        policy,
        task,
        episodes=cfg.episodes,
        num_envs=cfg.num_envs,
        seed=EVAL_SEED,
        out_dir=out_dir,
        videos=cfg.videos,
        name=name,
        env_options=cfg.env_options(task),
        max_steps=cfg.max_steps,
        instructions={task: cycle} if cycle else None,
    )


class _StudyClock:
    """The study's wall time over invocations: the seconds of the earlier ones, read from
    ``<out>/wall_s.json``, plus this one's; :meth:`save` writes the sum there (atomically)."""

    def __init__(self, out: Path) -> None:
        self.path, self.start = out / "wall_s.json", time.perf_counter()
        self.earlier = json.loads(self.path.read_text())["total_s"] if self.path.exists() else 0.0

    def save(self) -> float:
        total = self.earlier + time.perf_counter() - self.start
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.path, {"total_s": total})
        return total


def run_study(cfg: StudyConfig) -> dict[str, Any]:
    """Run the study (module docstring); returns what ``table.json`` holds."""
    for method in cfg.methods:
        cfg.policy_config(method)  # fail on an unknown method before any work
    for name in ("execute_by_task", "steps_by_task"):
        unknown = sorted(set(getattr(cfg, name)) - set(TASKS))
        if unknown:
            raise ValueError(f"{name}: unknown tasks {unknown}; expected some of {sorted(TASKS)}")
    for task, steps in cfg.steps_by_task.items():
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps_by_task[{task!r}]: expected a positive int, got {steps!r}")
    for task, method in cfg.runs():  # each run's k, and a run trained with another policy
        policy = cfg.policy_config(method, task)
        if latest_checkpoint(Path(cfg.out) / task / method) is not None:
            check_trained_as_asked(Path(cfg.out) / task / method, policy)
    if cfg.checkpoints < 1:
        raise ValueError(f"checkpoints: expected a positive int, got {cfg.checkpoints}")
    if cfg.threads is not None:
        torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    clock = _StudyClock(out)
    start = time.perf_counter()
    times: dict[str, float] = {}
    for task in cfg.tasks:
        t0 = time.perf_counter()
        collect_demos(cfg, task)
        times[f"{task}/collect_s"] = time.perf_counter() - t0
        clock.save()
        seeds = study_seeds(cfg, task)
        if set(seeds["demonstration"]) & set(seeds["evaluation"]):
            raise ValueError(
                f"seed: the demonstrations of {task} use reset seeds from {cfg.seed} on, which "
                f"overlap the evaluation seeds {EVAL_SEED} .. {EVAL_SEED + cfg.episodes - 1}; "
                "use a seed that keeps them apart"
            )
    t0 = time.perf_counter()
    for (task, method), seconds in train_runs(cfg, cfg.runs()).items():
        times[f"{task}/{method}/train_s"] = seconds
    times["train_wall_s"] = time.perf_counter() - t0
    clock.save()
    per_method: dict[str, list[dict[str, Any]]] = {m: [] for m in cfg.methods}
    for task, method in cfg.runs():
        run = out / task / method
        t0 = time.perf_counter()
        per_method[method].append(evaluate_checkpoint(cfg, task, run, run / "eval", method))
        times[f"{task}/{method}/eval_s"] = time.perf_counter() - t0
        clock.save()
    aggregated = {m: combine_tasks(blocks) for m, blocks in per_method.items()}
    per_instruction = instruction_table(aggregated)
    table = markdown_table(aggregated) + "\n\n" + summary_table(aggregated) + "\n"
    if per_instruction:
        table += "\n## Per instruction\n\n" + per_instruction + "\n"
    (out / "table.md").write_text(table)
    times["this_invocation_s"] = time.perf_counter() - start  # stages, tables and the rest
    times["total_s"] = clock.save()  # over every invocation of this study
    result = {
        "config": dataclasses.asdict(cfg),
        "success": {
            m: {t: b["success_rate"] for t, b in a["tasks"].items()} for m, a in aggregated.items()
        },
        "success_by_instruction": {
            m: {
                t: {i: r["success_rate"] for i, r in b["instructions"].items()}
                for t, b in a["tasks"].items()
                if "instructions" in b
            }
            for m, a in aggregated.items()
        },
        "seeds": {task: study_seeds(cfg, task) for task in cfg.tasks},
        "wall_time": times,
        "aggregated": aggregated,
    }
    write_json_atomic(out / "table.json", result)
    print(table)
    print(write_study_media(out, result, {(t, m): out / t / m / "eval" for t, m in cfg.runs()}))
    return result


BASELINES = (
    "recat",
    "no_memory",
    "short_history",
    "lstm",
    "gru",
    "attention_only",
    "recurrent_only",
    "gated_retrieval",
    "diffusion_policy",
    "diffusion_policy_h",
)
PROFILES: dict[str, StudyConfig] = {
    # 2 CPU cores: the main comparison on the three memory tasks, 20 rollouts per cell.
    "quick": StudyConfig(
        out="runs/table_quick",
        methods=("recat", "no_memory", "short_history"),
        demos=40,
        steps=3000,
        decoder_steps=32,
        episodes=20,
        videos=0,
        threads=1,
        train_workers=2,
        # whole chunks on count and timer, the paper's k = 4 on recall: each task's best for
        # ReCAT on validation starts (execute_horizon.json, execute_horizon_quick.json)
        execute_by_task={"count": 16, "timer": 16},
        instructions={
            "count": (COUNT_INSTRUCTION,),
            "timer": (TIMER_INSTRUCTION,),
            "recall": (RECALL_INSTRUCTION,),
        },
        # count's three scoops at the demo's 4,000 steps (3,000 left ReCAT short of 80% on
        # them); recall's episodes are the shortest (37 steps against two scoops' 62), so half
        # as many steps again see fewer frames than count's; 4,500 beat 3,000 on validation
        # starts (execute_horizon_recall_*_steps.json)
        steps_by_task={"count": 4000, "recall": 4500},
    ),
    # One GPU: every baseline at the small preset, fully random scenes, the paper's 20 rollouts.
    "full": StudyConfig(
        out="runs/table_full",
        methods=BASELINES,
        demos=50,
        layout_seed=None,
        control_hz=15.0,
        instructions={},
        preset="small",
        image_size=64,
        steps=20_000,
        batch_size=8,
        lr=3e-4,
        episodes=20,
        num_envs=8,
        videos=2,
    ),
}


COUNT_TIMES = (1, 2, 3)
"""the counts that the ``instructions`` study names: scoop once, twice, three times"""
WAIT_SECONDS = (6, 8, 10)
"""the waits (s) that the ``instructions`` study names: each longer than the short history's
window (8 frames at stride 10 at 15 Hz, 4.7 s; at stride 3 at the quick profile's 5 Hz, 4.2 s),
so that timing them needs a memory; waits of 2-4 s would lie inside it"""


def _instruction_profile(
    base: StudyConfig, out: str, flower: bool, timer: dict[str, bool], **changes
) -> StudyConfig:
    """``base`` on count and timer, each with the instructions that set its quantity
    (``timer``: the variant, :meth:`~recat_rl.envs.timer.TimerEnv.make_instruction`'s
    ``take_off`` / ``held``)."""
    instructions = {
        "count": tuple(CountEnv.make_instruction(n, flower=flower) for n in COUNT_TIMES),
        "timer": tuple(TimerEnv.make_instruction(t, **timer) for t in WAIT_SECONDS),
    }
    return dataclasses.replace(
        base,
        out=out,
        tasks=("count", "timer"),
        methods=("recat", "no_memory", "short_history"),
        instructions=instructions,
        **changes,
    )


INSTRUCTION_PROFILES: dict[str, StudyConfig] = {
    # 2 CPU cores: the quick table's recipe, scenes and timer (the pot gripped at the start,
    # taken off after the wait), no flower; 20 demos and 20 rollouts per instruction.
    "quick": _instruction_profile(
        PROFILES["quick"],
        "runs/instructions_quick",
        False,
        {"take_off": True, "held": True},
        demos=60,
        episodes=60,
    ),
    # One GPU: the full table's recipe and timer (the pepper added after the wait), fully
    # random scenes; 30 demos and 20 rollouts per instruction.
    "full": _instruction_profile(
        PROFILES["full"], "runs/instructions_full", True, {}, demos=90, episodes=60
    ),
}


ABLATIONS = (
    "recat",
    "recurrent_only",
    "attention_only",
    "rule_mamba3",
    "rule_gated_deltanet2",
    "dstate64",
    "dstate128",
    "depth2",
)
"""The paper's ablations (:data:`~recat_rl.training.methods.METHODS`): the hybrid memory
(``recat``) against recurrent-only and attention-only memory, the update rule at matched
parameters, the state size (the tiny preset's is 16) and the depth (2 blocks instead of 6).
The memoryless floor is the demo's and the table's ``no_memory``."""
ABLATION_PROFILES: dict[str, StudyConfig] = {
    # 2 CPU cores: the quick table's recipe on count with two scoops (40 demos, 3,000 steps,
    # 20 rollouts; the demo's and the table's until they moved to three scoops) at the paper's
    # k = 4 actions per chunk, per ablation.
    "quick": dataclasses.replace(
        PROFILES["quick"], out="runs/ablations_quick", tasks=("count",), methods=ABLATIONS,
        instructions={"count": (SHORT_INSTRUCTION,)}, steps=3000, execute_by_task={},
        steps_by_task={},
    ),
    # One GPU: the full table's recipe on the three memory tasks.
    "full": dataclasses.replace(PROFILES["full"], out="runs/ablations_full", methods=ABLATIONS),
}  # fmt: skip


def _results_name(argv: list[str], default: str) -> tuple[str, list[str]]:
    """The ``--name NAME`` (or ``--name=NAME``) of ``argv`` and the rest of it.

    Examples:
        >>> _results_name(["--quick", "--name", "ablations_seed1", "--seed", "1"], "ablations")
        ('ablations_seed1', ['--quick', '--seed', '1'])
        >>> _results_name(["--name=x"], "table"), _results_name([], "table")
        (('x', []), ('table', []))
    """
    rest, name, i = [], default, 0
    while i < len(argv):
        a = argv[i]
        if a == "--name" or a.startswith("--name="):
            value = a.partition("=")[2] if "=" in a else (argv[i + 1] if i + 1 < len(argv) else "")
            if not value or value.startswith("-") or "/" in value:
                raise SystemExit(
                    f"--name: expected a results file stem like {default}_seed1 (no '/', not "
                    f"an option), got {value!r}"
                )
            name, i = value, i + (1 if "=" in a else 2)
            continue
        rest.append(a)
        i += 1
    return name, rest


def _bench(argv: list[str] | None, name: str, profiles: dict[str, StudyConfig], doc: str) -> int:
    """The study of ``profiles["full"]`` (``profiles["quick"]`` with ``--quick``), any field
    overridable, recorded to ``benchmarks/results/<name>.json`` and ``<name>.md`` (``--name``
    sets another stem, e.g. for a second seed beside the first)."""
    import tyro  # the CLI parser is only needed here

    stem, argv = _results_name(list(argv or []), name)
    profile = "quick" if "--quick" in argv else "full"
    argv = [a for a in argv if a != "--quick"]
    cfg = tyro.cli(
        StudyConfig,
        default=profiles[profile],
        args=argv,
        prog=f"recat-rl bench {name} [--quick] [--name STEM]",
        description=doc,
    )
    result = run_study(cfg)
    path = Path("benchmarks/results")
    path.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path / f"{stem}.json", {"machine": machine(), "profile": profile, **result})
    table = (Path(cfg.out) / "table.md").read_text()
    figure = Path(cfg.out) / "comparison.png"
    if figure.exists():  # beside the table, as <stem>.png, so that its link works there too
        write_atomic(path / f"{stem}.png", lambda tmp: shutil.copyfile(figure, tmp))
        table = table.replace(f"]({figure.name})", f"]({stem}.png)")
    write_text_atomic(path / f"{stem}.md", table)
    return 0


def bench(argv: list[str] | None = None) -> int:
    """``recat-rl bench table [--quick]``: the study of a profile (``full`` unless ``--quick``),
    any field overridable, recorded to ``benchmarks/results/table.json`` and ``table.md``."""
    return _bench(argv, "table", PROFILES, bench.__doc__)


def bench_instructions(argv: list[str] | None = None) -> int:
    """``recat-rl bench instructions [--quick]``: instructions that set the quantity. One policy
    per method (recat, no_memory, short_history) learns count with "scoop once / twice / three
    times" and one timer with waits of 6, 8 and 10 s (:data:`WAIT_SECONDS`); success and the
    stage table per instruction and overall, with Wilson intervals (profile ``full`` unless
    ``--quick``, see :data:`INSTRUCTION_PROFILES`), recorded to
    ``benchmarks/results/instructions.json`` and ``instructions.md``."""
    return _bench(argv, "instructions", INSTRUCTION_PROFILES, bench_instructions.__doc__)


def bench_ablations(argv: list[str] | None = None) -> int:
    """``recat-rl bench ablations [--quick]``: the paper's ablations (:data:`ABLATIONS`) with
    the study's protocol (profile ``full`` unless ``--quick``, see :data:`ABLATION_PROFILES`),
    recorded to ``benchmarks/results/ablations.json`` and ``ablations.md``."""
    return _bench(argv, "ablations", ABLATION_PROFILES, bench_ablations.__doc__)
