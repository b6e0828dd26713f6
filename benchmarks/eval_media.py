"""Benchmark: what evaluation videos cost (``recat_rl.evaluation.evaluate`` with and without).

The demo's evaluation protocol (counting task, ``--episodes`` 10 held-out starts, 2 parallel
envs, 32 px policy cameras, fixed layout) with the tiny ReCAT policy (untrained: the timing
does not depend on what it learned: its action statistics are set around the home pose, and
every episode runs to ``--max-steps``), evaluated with
``videos=0`` and with ``videos=--videos`` (1, the demo's) at ``--video-size`` (256) px,
alternately, ``--repeats`` times each; the wall time of each ``evaluate`` call (rollouts,
overlay, encoding, reports), its median per setting and their ratio (target: at most 1.2).

Also per frame, on this process: the render camera at the video size against one 32 px policy
camera (PyBullet TinyRenderer), and the overlay plus H.264 encoding of a 256 px frame.

Writes ``benchmarks/results/eval_media.json`` and prints a table.

    python benchmarks/eval_media.py            # ~4 minutes on 2 shared cores
    python benchmarks/eval_media.py --quick    # 2 repeats of 60-step episodes
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import numpy as np
import torch

from _common import write_results
from recat_rl.envs.camera import render_image, side_image
from recat_rl.envs.count import CountEnv
from recat_rl.envs.robot import HOME, MAX_WIDTH
from recat_rl.evaluation.evaluate import evaluate
from recat_rl.evaluation.media import Caption, annotate, write_video
from recat_rl.modules.configuration import PolicyConfig


def per_frame_ms(video_size: int, frames: int = 30) -> dict[str, float]:
    env = CountEnv(image_size=32)
    env.reset(seed=0)
    timings = {}
    for name, render in (
        (f"render_camera_{video_size}px_ms", lambda: render_image(env.client, video_size)),
        ("policy_camera_32px_ms", lambda: side_image(env.client, 32)),
    ):
        tic = time.perf_counter()
        for _ in range(frames):
            render()
        timings[name] = 1e3 * (time.perf_counter() - tic) / frames
    clip = np.stack([render_image(env.client, video_size).transpose(1, 2, 0)] * frames)
    env.close()
    caption = Caption(env.instruction, ("step 10 (0.7 s)   stage: 1 scoop", "scoops: 1 of 2"))
    tic = time.perf_counter()
    drawn = annotate(clip, [caption] * frames)
    timings["overlay_ms"] = 1e3 * (time.perf_counter() - tic) / frames
    with tempfile.TemporaryDirectory() as tmp:
        tic = time.perf_counter()
        write_video(drawn, os.path.join(tmp, "clip.mp4"), fps=15)
        timings["encode_ms"] = 1e3 * (time.perf_counter() - tic) / frames
    return timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--videos", type=int, default=1)
    parser.add_argument("--video-size", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="2 repeats of 60-step episodes")
    args = parser.parse_args()
    if args.quick:
        args.repeats, args.max_steps = 2, 60
    policy = PolicyConfig(preset="tiny").build()  # 32 px images
    home = torch.tensor([*HOME, MAX_WIDTH], dtype=torch.float32)  # actions near the home pose
    policy.set_normalization({"mean": home, "std": torch.full_like(home, 0.05)}, "mean_std")
    options = {"image_size": 32, "layout_seed": 0}
    walls: dict[int, list[float]] = {0: [], args.videos: []}
    for _ in range(args.repeats):
        for videos in walls:
            with tempfile.TemporaryDirectory() as out:
                tic = time.perf_counter()
                evaluate(
                    policy,
                    "count",
                    episodes=args.episodes,
                    num_envs=args.num_envs,
                    seed=10_000,
                    out_dir=out,
                    videos=videos,
                    video_size=args.video_size,
                    env_options=options,
                    max_steps=args.max_steps,
                )
                walls[videos].append(time.perf_counter() - tic)
    without, with_videos = (statistics.median(walls[v]) for v in walls)
    frames = per_frame_ms(args.video_size)
    payload = {
        "protocol": {
            "task": "count",
            "policy": "ReCAT tiny (untrained), 32 px cameras",
            "episodes": args.episodes,
            "num_envs": args.num_envs,
            "max_steps": args.max_steps,
            "videos": args.videos,
            "video_size": args.video_size,
            "repeats": args.repeats,
        },
        "eval_s": {"without_videos": walls[0], "with_videos": walls[args.videos]},
        "median_s": {"without_videos": without, "with_videos": with_videos},
        "ratio": with_videos / without,
        "target_ratio": 1.2,
        "per_frame_ms": frames,
        "load_average": os.getloadavg(),
    }
    path = write_results("eval_media", payload)
    print(f"| evaluate ({args.episodes} episodes x {args.max_steps} steps) | median s | runs |")
    print("|---|---|---|")
    print(f"| no videos | {without:.1f} | {', '.join(f'{w:.1f}' for w in walls[0])} |")
    print(
        f"| {args.videos} video(s) at {args.video_size} px | {with_videos:.1f} | "
        f"{', '.join(f'{w:.1f}' for w in walls[args.videos])} |"
    )
    print(f"ratio {with_videos / without:.3f} (target <= 1.2)")
    print("per frame: " + ", ".join(f"{k} {v:.2f}" for k, v in frames.items()))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
