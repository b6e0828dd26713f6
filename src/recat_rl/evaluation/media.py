"""Figures and videos of an evaluation: the stage-wise bar plot (PNG) and rollout videos (mp4).

:func:`plot_stages` draws with matplotlib's Agg canvas directly (no ``pyplot``, no global
backend switch, so it is safe in headless runs and inside an interactive session).
:func:`write_video` encodes with ``imageio`` and its ``imageio-ffmpeg`` plugin (H.264,
``yuv420p``; odd frame sizes are padded by one edge pixel, since that format needs even sizes).

Examples:
    >>> import numpy as np, tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "clip.mp4")
    >>> frames = np.zeros((4, 16, 16, 3), np.uint8)
    >>> os.path.getsize(write_video(frames, path, fps=15)) > 0
    True
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from recat_rl.evaluation.stages import TASK_LABELS, task_columns


def plot_stages(
    aggregated_by_method: Mapping[str, Mapping[str, Any]], path: str | os.PathLike
) -> Path:
    """Grouped bars of the stage-wise outcomes: one panel per task, one bar colour per method.

    The y axis is the % of rollouts that reached each stage column (the columns of
    :func:`~recat_rl.evaluation.report.markdown_table`). Writes a PNG and returns its path.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    columns = task_columns(aggregated_by_method)
    methods = list(aggregated_by_method)
    width = 0.8 / len(methods)
    fig = Figure(figsize=(max(4.0, 1.1 * sum(len(c) for c in columns.values()) + 1.5), 3.8))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(columns), squeeze=False)[0]
    for ax, (task, cols) in zip(axes, columns.items(), strict=True):
        x = np.arange(len(cols))
        for j, method in enumerate(methods):
            stages = aggregated_by_method[method]["tasks"].get(task, {}).get("stages", {})
            rates = [100 * stages[k]["rate"] if k in stages else np.nan for k, _ in cols]
            ax.bar(x + (j - (len(methods) - 1) / 2) * width, rates, width, label=method)
        ax.set_xticks(x, [label for _, label in cols], rotation=35, ha="right", fontsize=8)
        ax.set_ylim(0, 105)
        ax.set_title(TASK_LABELS.get(task, task), fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("% of rollouts")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=110)
    return path


def write_video(frames: np.ndarray, path: str | os.PathLike, fps: float) -> Path:
    """Encode ``frames [T, H, W, 3]`` uint8 as an H.264 mp4 at ``fps``; return the path."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[0] < 1 or frames.shape[-1] != 3:
        raise ValueError(f"frames: expected shape [T, H, W, 3] with T >= 1, got {frames.shape}")
    if frames.dtype != np.uint8:
        raise ValueError(f"frames: expected dtype uint8, got {frames.dtype}")
    if not fps > 0:
        raise ValueError(f"fps: expected a positive frame rate, got {fps!r}")
    try:
        import imageio.v2 as imageio
    except ImportError as err:  # pragma: no cover - depends on the installation
        raise ImportError("write_video needs `pip install imageio imageio-ffmpeg`") from err
    _, h, w, _ = frames.shape
    frames = np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = imageio.get_writer(
        path, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=1, pixelformat="yuv420p"
    )
    try:
        for frame in frames:
            writer.append_data(frame)
    finally:
        writer.close()
    return path
