"""Figures and videos of an evaluation: the stage-wise bar plot (PNG), annotated rollout videos
and a side-by-side video of two methods (mp4).

:func:`plot_stages` draws with matplotlib's Agg canvas directly (no ``pyplot``, no global
backend switch, so it is safe in headless runs and inside an interactive session).
:func:`write_video` encodes with ``imageio`` and its ``imageio-ffmpeg`` plugin (H.264,
``yuv420p``; odd frame sizes are padded by one edge pixel, since that format needs even sizes).
:func:`annotate` draws a :class:`Caption` on each frame with Pillow's ``ImageDraw`` (its
FreeType default font): the instruction in a band at the top; the step, the time, the stage
reached and the task's count so far (:func:`frame_caption`) in a band at the bottom.

Examples:
    >>> import numpy as np, tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "clip.mp4")
    >>> frames = np.zeros((4, 16, 16, 3), np.uint8)
    >>> os.path.getsize(write_video(frames, path, fps=15)) > 0
    True
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from recat_rl.envs.registry import task_class
from recat_rl.envs.stages import StagedTask
from recat_rl.evaluation.metrics import wilson_interval
from recat_rl.evaluation.rollout import EpisodeResult
from recat_rl.evaluation.stages import TASK_LABELS, stage_columns, task_columns
from recat_rl.files import write_atomic


def plot_stages(
    aggregated_by_method: Mapping[str, Mapping[str, Any]],
    path: str | os.PathLike,
    *,
    title: str | None = None,
) -> Path:
    """Stage-wise bars of every method on one axis, with their Wilson intervals; writes a PNG.

    The x axis holds every task's stage columns (the columns of
    :func:`~recat_rl.evaluation.report.markdown_table`), task after task; each method has one
    bar per column: the % of its rollouts of that task that reached the stage, ``count / n``,
    with the 95% Wilson interval of ``count`` in ``n`` as error bar
    (:func:`~recat_rl.evaluation.metrics.wilson_interval`). The legend gives each method's
    pooled success with its interval; ``title`` (e.g. the run it came from) heads the figure.
    Returns the path.

    Examples:
        >>> import tempfile
        >>> from recat_rl.evaluation.report import results_aggregated
        >>> agg = results_aggregated({"config": {"episodes": 10},
        ...                           "success": {"recat": {"count": 0.7}}})
        >>> png = plot_stages(agg, Path(tempfile.mkdtemp()) / "stages.png", title="run x")
        >>> png.name, png.stat().st_size > 1000
        ('stages.png', True)
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    columns = task_columns(aggregated_by_method)
    methods = list(aggregated_by_method)
    slots = [(task, key, label) for task, cols in columns.items() for key, label in cols]
    gaps = np.cumsum(
        [0] + [1 if slots[i][0] != slots[i - 1][0] else 0 for i in range(1, len(slots))]
    )
    x = np.arange(len(slots)) + 0.6 * gaps
    width = 0.8 / len(methods)
    fig = Figure(figsize=(min(16.0, max(5.0, 0.25 * len(slots) * (len(methods) + 1) + 2)), 4.2))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for j, method in enumerate(methods):
        agg = aggregated_by_method[method]
        rates, low, high = [], [], []
        for task, key, _ in slots:
            block = agg["tasks"].get(task, {})
            stage = block.get("stages", {}).get(key)
            if stage is None:
                rates.append(np.nan)
                low.append(0.0)
                high.append(0.0)
                continue
            lo, hi = wilson_interval(stage["count"], block["episodes"])
            rates.append(100 * stage["rate"])
            low.append(100 * (stage["rate"] - lo))
            high.append(100 * (hi - stage["rate"]))
        avg = agg["average"]
        pooled = "success {:.0f}% [{:.0f}, {:.0f}]".format(
            100 * avg["pooled_success_rate"], *(100 * v for v in avg["pooled_success_ci"])
        )
        ax.bar(
            x + (j - (len(methods) - 1) / 2) * width,
            rates,
            width,
            yerr=[low, high],
            capsize=2,
            error_kw={"elinewidth": 0.8},
            label=f"{method}: {pooled}",
        )
    labels = [
        label if len(columns) == 1 else f"{TASK_LABELS.get(task, task)}: {label}"
        for task, _, label in slots
    ]
    ax.set_xticks(x, labels, rotation=35, ha="right", fontsize=8)
    ax.set_ylim(0, 100 + 12 * ((len(methods) + 2) // 3))  # head room for the legend
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("% of rollouts (95% Wilson interval)")
    if len(columns) == 1:
        task = next(iter(columns))
        ax.set_xlabel(TASK_LABELS.get(task, task), fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", ncol=min(3, len(methods)))
    if title:
        ax.set_title("\n".join(textwrap.wrap(title, int(13 * fig.get_figwidth()))), fontsize=8)
    fig.tight_layout()
    return write_atomic(path, lambda tmp: fig.savefig(tmp, format="png", dpi=100))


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

    def encode(tmp: Path) -> None:
        writer = imageio.get_writer(
            tmp,
            format="FFMPEG",
            fps=fps,
            codec="libx264",
            macro_block_size=1,
            pixelformat="yuv420p",
        )
        try:
            for frame in frames:
                writer.append_data(frame)
        finally:
            writer.close()

    return write_atomic(path, encode)


def read_video(path: str | os.PathLike) -> tuple[np.ndarray, float]:
    """The frames of a video file as ``[T, H, W, 3]`` uint8 and its frame rate (``imageio``'s
    ffmpeg reader).

    Examples:
        >>> import tempfile
        >>> clip = write_video(np.zeros((3, 32, 48, 3), np.uint8), Path(tempfile.mkdtemp())
        ...                    / "clip.mp4", fps=15)
        >>> frames, fps = read_video(clip)
        >>> frames.shape, fps
        ((3, 32, 48, 3), 15.0)
    """
    import imageio.v2 as imageio

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"video: no file {path}")
    with imageio.get_reader(path, format="FFMPEG") as reader:
        fps = float(reader.get_meta_data()["fps"])
        return np.stack([np.asarray(f)[..., :3] for f in reader]), fps


class Caption(NamedTuple):
    """What the overlay of one frame says: ``top`` (wrapped to the width) and ``bottom`` lines.

    Examples:
        >>> Caption("put the sponge back", ("step 3 (0.2 s)   stage: start",)).bottom[0][:6]
        'step 3'
    """

    top: str
    bottom: tuple[str, ...]


def _progress(task: str, stages: Mapping[str, Any]) -> str:
    """The task class's :meth:`~recat_rl.envs.stages.StagedTask.progress_caption` (the default
    one for a name that is no registered task)."""
    return (task_class(task) or StagedTask).progress_caption(stages)


def stage_reached(task: str, stages: Mapping[str, Any]) -> str:
    """The label of the last column of the stage-wise table that ``stages`` (the task's stage
    fields and ``"success"``) counts in, ``"start"`` when none.

    Examples:
        >>> stage_reached("recall", {"on_plate": True, "returned_wrong": False,
        ...                          "success": False})
        'sponge on plate'
    """
    success = bool(stages["success"])
    reached = [c.label for c in stage_columns(task, [stages]) if c.counts(stages, success)]
    return reached[-1] if reached else "start"


def frame_caption(
    task: str, instruction: str, step: int, stages: Mapping[str, Any], control_hz: float
) -> Caption:
    """The overlay of the frame after ``step`` control steps of an episode of ``task``.

    ``stages`` holds the task's stage fields and ``"success"`` at that frame (as
    :attr:`EpisodeResult.frame_stages`). Top: the instruction. Bottom: ``step <step> (<t> s)``
    with ``t = step / control_hz``; ``stage: <label>``, the last column of the stage-wise table
    (:func:`~recat_rl.evaluation.stages.stage_columns`) that the frame already counts in
    (``start`` when none); and the count so far (scoops of the counting task, seconds waited
    of the timer, the return error of the recall task, else the task's numeric fields).

    Examples:
        >>> stages = {"scoops": 1, "tool_down": False, "flower_planted": False,
        ...           "count_target": 2, "success": False}
        >>> frame_caption("count", "transfer two scoops", 30, stages, 15.0).bottom
        ('step 30 (2.0 s)   stage: 1 scoop', 'scoops: 1 of 2')
    """
    status = f"step {step} ({step / control_hz:.1f} s)   stage: {stage_reached(task, stages)}"
    progress = _progress(task, stages)
    return Caption(instruction, (status, progress) if progress else (status,))


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def _wrap(text: str, font, width: float) -> list[str]:
    """``text`` in lines of words no wider than ``width`` px in ``font`` (a longer word alone)."""
    lines: list[str] = []
    for word in text.split():
        if lines and font.getlength(f"{lines[-1]} {word}") <= width:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return lines


def annotate(frames: np.ndarray, captions: Sequence[Caption]) -> np.ndarray:
    """``frames [T, H, W, 3]`` uint8 with ``captions[t]`` drawn on frame ``t`` (a copy).

    Each caption's text is white on a translucent dark band: ``top`` wrapped to the frame
    width at the top, the ``bottom`` lines at the bottom; the font size is ``H / 23`` px
    (at least 8). Raises ``ValueError`` when there is not one caption per frame.

    Examples:
        >>> frames = np.zeros((2, 64, 64, 3), np.uint8)
        >>> out = annotate(frames, [Caption("go", ("step 0",)), Caption("go", ("step 1",))])
        >>> out.shape, bool(out[:, -10:].any()), bool(frames.any())
        ((2, 64, 64, 3), True, False)
    """
    from PIL import Image, ImageDraw

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames: expected uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
    if len(captions) != len(frames):
        raise ValueError(f"captions: expected one per frame ({len(frames)}), got {len(captions)}")
    _, h, w, _ = frames.shape
    size = max(8, h // 23)
    font = _font(size)
    out = np.empty_like(frames)
    for t, (frame, caption) in enumerate(zip(frames, captions, strict=True)):
        image = Image.fromarray(frame).convert("RGBA")
        layer = Image.new("RGBA", image.size, (0, 0, 0, 0))
        draw = ImageDraw.Draw(layer)
        top = _wrap(caption.top, font, w - 6)
        line = size + 2
        if top:
            draw.rectangle((0, 0, w, 4 + line * len(top)), fill=(0, 0, 0, 150))
        for i, text in enumerate(top):
            draw.text((3, 2 + line * i), text, font=font, fill=(255, 255, 255, 255))
        y0 = h - 4 - line * len(caption.bottom)
        if caption.bottom:
            draw.rectangle((0, y0, w, h), fill=(0, 0, 0, 150))
        for i, text in enumerate(caption.bottom):
            draw.text((3, y0 + 2 + line * i), text, font=font, fill=(255, 255, 255, 255))
        out[t] = np.asarray(Image.alpha_composite(image, layer).convert("RGB"))
    return out


def write_episode_video(result: EpisodeResult, path: str | os.PathLike, control_hz: float) -> Path:
    """The recorded episode ``result`` as an mp4 at the control rate, each frame annotated with
    its :func:`frame_caption`; returns the path.

    Examples:
        >>> import tempfile
        >>> stages = {"grasped": False, "placed": False, "success": False}
        >>> episode = EpisodeResult("pick_place", 0, 0, False, stages, 1, False, True,
        ...     float("nan"), "put the blue cube on the green target", 0.0, "rss",
        ...     frames=np.zeros((2, 64, 64, 3), np.uint8), frame_stages=[stages, stages])
        >>> mp4 = write_episode_video(episode, Path(tempfile.mkdtemp()) / "e.mp4", 15.0)
        >>> read_video(mp4)[0].shape
        (2, 64, 64, 3)
    """
    if result.frames is None or result.frame_stages is None:
        raise ValueError(f"result: episode {result.episode} of {result.task} was not recorded")
    captions = [
        frame_caption(result.task, result.instruction, t, stages, control_hz)
        for t, stages in enumerate(result.frame_stages)
    ]
    return write_video(annotate(result.frames, captions), path, fps=control_hz)


def side_by_side(videos: Mapping[str, str | os.PathLike], path: str | os.PathLike) -> Path:
    """One mp4 of the ``videos`` (``{pane title: video file}``) next to each other, left to
    right, each under a band with its title, at their frame rate; returns the path.

    The panes must have the same height and frame rate; a shorter video holds its last frame
    until the longest ends (so each pane ends on its final outcome).

    Examples:
        >>> import tempfile
        >>> folder = Path(tempfile.mkdtemp())
        >>> a = write_video(np.zeros((2, 64, 64, 3), np.uint8), folder / "a.mp4", fps=15)
        >>> b = write_video(np.zeros((4, 64, 64, 3), np.uint8), folder / "b.mp4", fps=15)
        >>> read_video(side_by_side({"A": a, "B": b}, folder / "ab.mp4"))[0].shape
        (4, 78, 128, 3)
    """
    if len(videos) < 2:
        raise ValueError(f"videos: expected two or more {{title: path}}, got {len(videos)}")
    read = {title: read_video(file) for title, file in videos.items()}
    clips = {title: clip for title, (clip, _) in read.items()}
    heights = {title: clip.shape[1] for title, clip in clips.items()}
    rates = {title: fps for title, (_, fps) in read.items()}
    if len(set(heights.values())) != 1 or len(set(rates.values())) != 1:
        raise ValueError(
            f"videos: expected panes of one height and frame rate, got heights {heights}, "
            f"frame rates {rates}"
        )
    length = max(len(c) for c in clips.values())
    h = next(iter(heights.values()))
    band = max(8, h // 23) + 6
    panes = []
    for title, clip in clips.items():
        held = np.concatenate([clip, np.repeat(clip[-1:], length - len(clip), axis=0)])
        header = annotate(np.zeros((1, band, clip.shape[2], 3), np.uint8), [Caption("", (title,))])
        panes.append(np.concatenate([np.repeat(header, length, axis=0), held], axis=1))
    return write_video(np.concatenate(panes, axis=2), path, fps=next(iter(rates.values())))
