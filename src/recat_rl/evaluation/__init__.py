"""Evaluation: rollouts in batched TorchRL envs, stage-wise metrics, latency, smoothness.

- :func:`run_episodes` (:mod:`~recat_rl.evaluation.rollout`): N seeded rollouts of a TorchRL
  policy on a task -> :class:`EpisodeResult` per episode;
- :func:`aggregate`, :func:`write_eval_info`, :func:`markdown_table`, :func:`summary_table`,
  :func:`instruction_table` (per instruction, for tasks evaluated on several),
  :func:`verdict`, :func:`write_study_media` (:mod:`~recat_rl.evaluation.report`),
  :func:`plot_stages`, :func:`write_video`, :func:`annotate`, :func:`frame_caption`,
  :func:`side_by_side` (:mod:`~recat_rl.evaluation.media`): success with Wilson intervals, the
  paper's stage-wise table, latency, peak memory, parameters, SPARC; ``eval_info.json``,
  Markdown, PNG, annotated mp4 videos, the side-by-side video and comparison figure of a study;
- :func:`wilson_interval`, :func:`sparc`, :func:`joint_sparc`, :func:`latency_stats`
  (:mod:`~recat_rl.evaluation.metrics`);
- :class:`ExpertPolicy`: the scripted expert as a policy (reference row);
- :func:`evaluate`: all of it for several tasks, written under one folder.

Examples:
    >>> from recat_rl.evaluation import wilson_interval
    >>> [round(x, 3) for x in wilson_interval(40, 60)]
    [0.541, 0.773]
"""

from recat_rl.evaluation.evaluate import evaluate
from recat_rl.evaluation.expert import ExpertPolicy
from recat_rl.evaluation.media import (
    annotate,
    frame_caption,
    plot_stages,
    side_by_side,
    write_video,
)
from recat_rl.evaluation.metrics import joint_sparc, latency_stats, sparc, wilson_interval
from recat_rl.evaluation.report import (
    aggregate,
    instruction_table,
    markdown_table,
    summary_table,
    verdict,
    write_eval_info,
    write_study_media,
)
from recat_rl.evaluation.rollout import EpisodeResult, run_episodes, stage_fields
from recat_rl.evaluation.stages import StageColumn, stage_columns

__all__ = [
    "EpisodeResult",
    "ExpertPolicy",
    "StageColumn",
    "aggregate",
    "annotate",
    "evaluate",
    "frame_caption",
    "instruction_table",
    "joint_sparc",
    "latency_stats",
    "markdown_table",
    "plot_stages",
    "run_episodes",
    "side_by_side",
    "sparc",
    "stage_columns",
    "stage_fields",
    "summary_table",
    "verdict",
    "wilson_interval",
    "write_eval_info",
    "write_study_media",
    "write_video",
]
