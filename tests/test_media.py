"""Evaluation media: render-camera videos with overlays, side-by-side video, comparison figure.

Real PyBullet envs (a ParallelEnv of two workers where it matters), real mp4 files decoded
back with imageio, real PNGs; short episodes so the module runs in well under a minute.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from tensordict.nn import TensorDictModule, TensorDictModuleBase

from recat_rl.envs import make_env
from recat_rl.envs.camera import render_image
from recat_rl.envs.recording import VIDEO_FRAME
from recat_rl.envs.torchrl_env import base_task
from recat_rl.evaluation.evaluate import evaluate
from recat_rl.evaluation.expert import ExpertPolicy
from recat_rl.evaluation.figure import main as figure_main
from recat_rl.evaluation.media import (
    Caption,
    annotate,
    frame_caption,
    read_video,
    side_by_side,
    write_video,
)
from recat_rl.evaluation.report import results_aggregated, write_study_media
from recat_rl.evaluation.rollout import run_episodes

ROOT = Path(__file__).resolve().parents[1]
STILL = TensorDictModule(lambda s: s.clone(), [("observation", "state")], ["action"])
POLICY_VIEW = {"image_size": 16, "render_images": False}


class SeesFrames(TensorDictModuleBase):
    """Holds the arm still; logs which rows' tensordicts carry a rendered video frame."""

    def __init__(self) -> None:
        super().__init__()
        self.in_keys, self.out_keys = [("observation", "state")], ["action"]
        self.rendered: list[list[bool]] = []

    def forward(self, td):
        self.rendered.append([f is not None for f in td.get(VIDEO_FRAME).tolist()])
        td["action"] = td["observation", "state"].clone()
        return td


def test_only_recorded_episodes_render_the_camera_at_the_requested_size():
    policy = SeesFrames()
    results = run_episodes(
        policy,
        "count",
        episodes=3,
        num_envs=2,
        max_steps=4,
        record_video=1,
        video_size=96,
        env_options=POLICY_VIEW,  # the policy sees no pixels: the video camera is separate
        serial=True,  # test_evaluation runs the same through a ParallelEnv's pipes
    )
    recorded, *others = results
    assert recorded.frames.shape == (5, 96, 96, 3) and recorded.frames.dtype == np.uint8
    assert len(recorded.frame_stages) == 5
    assert recorded.frame_stages[0] == {
        "scoops": 0,
        "tool_down": False,
        "flower_planted": False,
        "plant_flower": True,
        "count_target": 2,
        "success": False,
    }
    assert all(r.frames is None and r.frame_stages is None for r in others)
    # row 0 renders episode 0 only (not episode 2 after it), row 1 (episode 1) never
    assert policy.rendered == [[True, False]] * 4 + [[False, False]] * 4
    # the first frame is the render camera of that start (seed 0), rendered in the worker
    env = make_env("count", **POLICY_VIEW)
    env.reset(seed=0)
    expected = render_image(base_task(env).client, 96).transpose(1, 2, 0)
    env.close()
    assert np.array_equal(recorded.frames[0], expected)


def test_video_files_have_the_requested_size_and_one_frame_per_step(tmp_path):
    evaluate(
        STILL,
        "pick_place",
        episodes=2,
        num_envs=1,
        out_dir=tmp_path,
        videos=1,
        video_size=128,
        max_steps=6,
        env_options={"image_size": 16},
    )
    frames, fps = read_video(tmp_path / "videos" / "pick_place_episode000.mp4")
    assert frames.shape == (7, 128, 128, 3) and fps == 15.0  # reset frame + 6 steps
    assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == ["pick_place_episode000.mp4"]
    info = json.loads((tmp_path / "eval_info.json").read_text())
    assert [e["video"] for e in info["per_episode"]] == ["videos/pick_place_episode000.mp4", None]


def test_overlay_follows_the_stage_of_a_real_rollout():
    (result,) = run_episodes(
        ExpertPolicy(),
        "count",
        episodes=1,
        num_envs=1,
        max_steps=130,
        record_video=1,
        video_size=64,
        env_options={"image_size": 16, "layout_seed": 0},
    )
    scoops = [s["scoops"] for s in result.frame_stages]
    assert scoops[0] == 0 and max(scoops) >= 1, "the expert makes its first scoop by step 130"
    first = scoops.index(1)
    before = frame_caption(
        "count", result.instruction, first - 1, result.frame_stages[first - 1], 15
    )
    after = frame_caption("count", result.instruction, first, result.frame_stages[first], 15)
    assert before.top == after.top == result.instruction
    assert before.bottom[0].endswith("stage: 0 scoops") and before.bottom[1] == "scoops: 0 of 2"
    assert after.bottom[0].endswith("stage: 1 scoop") and after.bottom[1] == "scoops: 1 of 2"
    assert after.bottom[0].startswith(f"step {first} ({first / 15:.1f} s)")
    # drawn on the same frame, only the bottom band differs
    frame = np.repeat(result.frames[first : first + 1], 2, axis=0)
    drawn = annotate(frame, [before, after])
    changed = np.flatnonzero((drawn[0] != drawn[1]).any(axis=(1, 2)))
    assert changed.size and changed.min() >= 64 - 4 - 2 * (8 + 2)  # two lines of the 8 px font
    assert not np.array_equal(drawn[0], frame[0])  # the overlay is drawn


def test_timer_and_recall_captions_count_what_the_task_measures():
    timer = {"pot_on_stove": True, "wait_s": 1.5, "left_wait": False, "wait_early": False,
             "wait_late": False, "wait_ok": False, "pepper_in_pot": False, "wait_target": 3.0,
             "success": False}  # fmt: skip
    assert frame_caption("timer", "wait", 45, timer, 15).bottom == (
        "step 45 (3.0 s)   stage: pot on stove",
        "waited: 1.5 s of 3 s",
    )
    recall = {"on_plate": True, "returned": True, "return_error": 0.012,
              "returned_right": True, "returned_wrong": False, "success": True}  # fmt: skip
    assert frame_caption("recall", "put back", 0, recall, 15).bottom[1] == (
        "returned 1.2 cm from its start"
    )


def test_study_media_side_by_side_figure_and_links(tmp_path):
    dirs = {}
    blocks = {}
    for method, policy in (("recat", ExpertPolicy()), ("no_memory", STILL)):
        dirs[("pick_place", method)] = tmp_path / "pick_place" / method / "eval"
        blocks[method] = evaluate(
            policy,
            "pick_place",
            episodes=1,
            num_envs=1,
            seed=10_000,
            out_dir=dirs[("pick_place", method)],
            videos=1,
            video_size=64,
            max_steps=8 if method == "no_memory" else None,
            name=method,
            env_options={"image_size": 16},
        )
    results = {"config": {"out": str(tmp_path), "episodes": 1}, "aggregated": blocks}
    (tmp_path / "table.md").write_text("| table |\n")
    printed = write_study_media(tmp_path, results, dirs)

    video = tmp_path / "side_by_side_pick_place.mp4"
    frames, _ = read_video(video)
    expert, _ = read_video(dirs[("pick_place", "recat")] / "videos/pick_place_episode000.mp4")
    still, _ = read_video(dirs[("pick_place", "no_memory")] / "videos/pick_place_episode000.mp4")
    band = frames.shape[1] - 64
    assert frames.shape[0] == len(expert) > len(still) == 9 and frames.shape[2] == 128
    assert 0 < band < 20
    # left pane: ReCAT's rollout, right pane: the memoryless one, holding its last frame
    left, right = frames[:, band:, :64].astype(int), frames[:, band:, 64:].astype(int)
    assert np.abs(left - expert).mean() < 6 and np.abs(right[:9] - still).mean() < 6
    assert np.abs(right[-1] - still[-1]).mean() < 6 and np.abs(left[-1] - expert[0]).mean() > 1
    assert (tmp_path / "comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = (tmp_path / "table.md").read_text()
    assert table.startswith("| table |\n")
    assert "(comparison.png)" in table and "(side_by_side_pick_place.mp4)" in table
    assert "(pick_place/recat/eval/videos/pick_place_episode000.mp4)" in table
    assert "recat 100% [" in table and "no_memory 0% [" in table
    assert f"side-by-side video (pick_place, seed 10000): {video}" in printed
    assert printed.splitlines()[-1].startswith("verdict: success on pick_place: recat 100%")


def test_side_by_side_panes_and_bad_input(tmp_path):
    red = np.zeros((3, 32, 32, 3), np.uint8)
    red[..., 0] = np.array([60, 120, 200], np.uint8)[:, None, None]  # a red that brightens
    blue = np.zeros((5, 32, 32, 3), np.uint8)
    blue[..., 2] = 200
    a = write_video(red, tmp_path / "a.mp4", fps=15)
    b = write_video(blue, tmp_path / "b.mp4", fps=15)
    frames, fps = read_video(side_by_side({"A": a, "B": b}, tmp_path / "ab.mp4"))
    assert fps == 15.0 and frames.shape[0] == 5 and frames.shape[2] == 64
    body = frames[:, -32:].astype(int)
    assert (body[0, :, :32, 0] < 90).all() and (body[:, :, 32:, 2] > 150).all()
    assert (body[2:, :, :32, 0] > 170).all()  # the shorter pane holds its last frame
    with pytest.raises(ValueError, match="two or more"):
        side_by_side({"A": a}, tmp_path / "x.mp4")
    small = write_video(red[:, :16, :16], tmp_path / "small.mp4", fps=15)
    with pytest.raises(ValueError, match="one height"):
        side_by_side({"A": a, "S": small}, tmp_path / "x.mp4")
    with pytest.raises(ValueError, match="one per frame"):
        annotate(red, [Caption("x", ())])
    with pytest.raises(ValueError, match="video_size"):
        run_episodes(STILL, "count", record_video=1, episodes=1, video_size=8)
    with pytest.raises(ValueError, match="video_size"):
        run_episodes(STILL, "count", episodes=1, env_options={"video_size": 64})
    with pytest.raises(ValueError, match="video_size"):
        make_env("count", video_size=2048)


def test_figure_command_from_results_files(tmp_path, capsys):
    out = tmp_path / "docs" / "comparison.png"
    assert figure_main([str(ROOT / "benchmarks/results/table.json"), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert capsys.readouterr().out.strip() == f"comparison figure: {out}"
    demo = tmp_path / "demo.json"
    demo.write_text(json.dumps({"config": {"episodes": 10}, "success": {"recat": {"count": 0.7}}}))
    assert figure_main([str(demo)]) == 0 and (tmp_path / "comparison.png").stat().st_size > 0
    agg = results_aggregated(json.loads(demo.read_text()))
    assert agg["recat"]["tasks"]["count"]["success_ci"] == pytest.approx([0.3968, 0.8922], abs=1e-4)
    demo.write_text(json.dumps({"config": {}}))
    assert figure_main([str(demo)]) == 2
    assert 'expected "aggregated"' in capsys.readouterr().err
