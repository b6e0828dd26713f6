"""Evaluation: rollouts in batched TorchRL envs, stage-wise metrics, latency, smoothness.

- :func:`run_episodes` (:mod:`~recat_rl.evaluation.rollout`): N seeded rollouts of a TorchRL
  policy on a task -> :class:`EpisodeResult` per episode;
- :func:`aggregate`, :func:`write_eval_info`, :func:`markdown_table`, :func:`summary_table`
  (:mod:`~recat_rl.evaluation.report`), :func:`plot_stages`, :func:`write_video`
  (:mod:`~recat_rl.evaluation.media`): success with Wilson intervals, the paper's stage-wise
  table, latency, peak memory, parameters, SPARC; ``eval_info.json``, Markdown, PNG, mp4;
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
from recat_rl.evaluation.media import plot_stages, write_video
from recat_rl.evaluation.metrics import joint_sparc, latency_stats, sparc, wilson_interval
from recat_rl.evaluation.report import (
    aggregate,
    markdown_table,
    summary_table,
    write_eval_info,
)
from recat_rl.evaluation.rollout import EpisodeResult, run_episodes, stage_fields
from recat_rl.evaluation.stages import StageColumn, stage_columns

__all__ = [
    "EpisodeResult",
    "ExpertPolicy",
    "StageColumn",
    "aggregate",
    "evaluate",
    "joint_sparc",
    "latency_stats",
    "markdown_table",
    "plot_stages",
    "run_episodes",
    "sparc",
    "stage_columns",
    "stage_fields",
    "summary_table",
    "wilson_interval",
    "write_eval_info",
    "write_video",
]
