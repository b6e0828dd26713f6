"""Demonstration data: collection to disk, replay-buffer loading, statistics, LeRobot v3.

Examples:
    >>> from recat_rl.data import load_demonstrations, compute_stats, CollectConfig
    >>> CollectConfig().image_size
    64
"""

from recat_rl.data.collect import CollectConfig, collect
from recat_rl.data.dataset import dataset_identity, dataset_stats, load_demonstrations
from recat_rl.data.stats import compute_stats, load_stats

__all__ = [
    "CollectConfig",
    "collect",
    "compute_stats",
    "dataset_identity",
    "dataset_stats",
    "load_demonstrations",
    "load_stats",
]
