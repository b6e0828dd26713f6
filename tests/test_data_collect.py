"""Collection to disk: layout, resume after an interruption, reading back as a replay buffer."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from recat_rl.data.collect import CollectConfig, collect
from recat_rl.data.dataset import load_demonstrations
from recat_rl.data.episodes import finished_episodes, read_episode, read_manifest, write_manifest


def config(out, episodes, **kw):
    kw = {"task": "pick_place", "image_size": 16, "progress": False, **kw}
    return CollectConfig(episodes=episodes, out=str(out), **kw)


class StopCollectionError(Exception):
    """Raised by the test hook to interrupt a collection."""


def stop_after(n):
    def hook(index):
        if index + 1 >= n:
            raise StopCollectionError(index)

    return hook


def check_dataset(out, n):
    manifest = read_manifest(out)
    assert finished_episodes(out) == list(range(n))
    assert [e["index"] for e in manifest["episodes"]] == list(range(n))
    attempts = [e["attempt"] for e in manifest["episodes"]] + manifest["failed_attempts"]
    assert sorted(attempts) == list(range(manifest["next_attempt"]))  # each attempt once
    for e in manifest["episodes"]:
        ep = read_episode(out, e["index"])
        assert ep.shape[0] == e["steps"] and (ep["episode"] == e["index"]).all()
        assert ep["is_init"][0, 0] and not ep["is_init"][1:].any()
        assert ep["next", "done"][-1, 0] and not ep["next", "done"][:-1].any()
        assert ep["next", "success"][-1, 0]
    return manifest


def test_collect_layout_and_replay_buffer(tmp_path):
    out = tmp_path / "demos"
    assert collect(config(out, 2)) == [0, 1]
    check_dataset(out, 2)
    ep = read_episode(out, 0)
    assert ep["observation", "image", "side"].shape[1:] == (3, 16, 16)
    assert ("next", "observation", "image") not in ep.keys(True)  # compact: rebuilt on sampling
    assert ep[0]["language_instruction"] == "put the blue cube on the green target"

    rb = load_demonstrations(out, batch_size=40, slice_len=20)
    sample = rb.sample()
    assert sample.shape == (40,) and sample["action"].shape == (40, 8)
    episodes = sample["episode"].view(2, 20)
    assert (episodes == episodes[:, :1]).all()  # each slice stays inside one episode
    steps = sample["step_count"].view(2, 20)
    assert (steps.diff(dim=1) == 1).all()
    nxt = sample["next", "observation", "image", "side"].view(2, 20, 3, 16, 16)
    now = sample["observation", "image", "side"].view(2, 20, 3, 16, 16)
    assert torch.equal(nxt[:, :-1], now[:, 1:])  # next images rebuilt from the following row
    stats = rb.stats
    assert stats["action"]["mean"].shape == (8,) and stats["observation.state"]["std"].shape == (8,)
    assert (stats["action"]["min"] <= stats["action"]["mean"]).all()


def test_resume_after_an_exception_keeps_every_episode_once(tmp_path):
    out = tmp_path / "demos"
    with pytest.raises(StopCollectionError):
        collect(config(out, 4, render_images=False), on_episode=stop_after(2))
    assert finished_episodes(out) == [0, 1]
    first = read_episode(out, 0)["action"].clone()
    assert collect(config(out, 3, render_images=False)) == [0, 1, 2]
    manifest = check_dataset(out, 3)
    assert [e["seed"] for e in manifest["episodes"]] == [0, 1, 2]
    assert torch.equal(read_episode(out, 0)["action"], first)
    assert len(load_demonstrations(out)) == sum(e["steps"] for e in manifest["episodes"])


def test_crash_between_episode_and_manifest_is_adopted(tmp_path):
    out = tmp_path / "demos"
    collect(config(out, 2, render_images=False))
    manifest = read_manifest(out)
    manifest["episodes"], manifest["next_attempt"] = manifest["episodes"][:1], 1
    write_manifest(out, manifest)  # as if killed after renaming episode 1 into place
    (out / "episodes" / ".tmp-000002").mkdir()  # and a half-written episode 2
    collect(config(out, 3, render_images=False))
    manifest = check_dataset(out, 3)
    assert [e["attempt"] for e in manifest["episodes"]] == [0, 1, 2]
    assert not (out / "episodes" / ".tmp-000002").exists()


def test_resume_after_the_process_is_killed(tmp_path):
    out = tmp_path / "demos"
    cmd = [
        sys.executable,
        "-m",
        "recat_rl.cli",
        "collect",
        "--task",
        "pick_place",
        "--episodes",
        "50",
        "--out",
        str(out),
        "--image-size",
        "16",
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while len(finished_episodes(out)) < 2 and time.time() < deadline:
            time.sleep(0.1)
        os.kill(proc.pid, signal.SIGKILL)  # mid-collection, no cleanup
    finally:
        proc.wait()
    done = finished_episodes(out)
    assert 2 <= len(done) < 50
    collect(config(out, len(done) + 1))
    check_dataset(out, len(done) + 1)


def test_mismatching_dataset_is_refused(tmp_path):
    out = tmp_path / "demos"
    collect(config(out, 1, render_images=False))
    with pytest.raises(ValueError, match="holds a dataset of"):
        collect(config(out, 2, task="count", render_images=False))
    with pytest.raises(ValueError, match="unknown task"):
        collect(config(tmp_path / "x", 1, task="stack"))
    with pytest.raises(ValueError, match="episodes"):
        collect(config(tmp_path / "y", 0))
    assert json.loads((out / "manifest.json").read_text())["task"] == "pick_place"
