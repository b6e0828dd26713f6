"""Damaged episodes are refused by name and repaired by ``collect --repair``; datasets are safe
under a second ``collect`` and under readers (issue 19, items 2 and 3)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from recat_rl.data.collect import CollectConfig, collect
from recat_rl.data.dataset import dataset_stats, load_demonstrations
from recat_rl.data.episodes import (
    DamagedDataError,
    dataset_lock,
    episode_dir,
    finished_episodes,
    merged_storage,
    read_episode,
)


def config(out, episodes, **kw):
    kw = {"task": "pick_place", "image_size": 16, "render_images": False, "progress": False, **kw}
    return CollectConfig(episodes=episodes, out=str(out), **kw)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "demos"
    collect(config(out, 3))
    return out


@pytest.fixture
def three(clean, tmp_path):
    """A fresh copy of a 3-episode dataset (each test damages its own)."""
    return Path(shutil.copytree(clean, tmp_path / "demos"))


def test_truncated_episode_is_refused_by_name_and_never_extended(three):
    original = read_episode(three, 2)["action"].clone()
    path = episode_dir(three, 2) / "action.memmap"
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(100)
    with pytest.raises(DamagedDataError, match=r"000002/action\.memmap: 100 bytes, expected"):
        read_episode(three, 2)
    (three / "buffer" / "episodes.json").unlink()  # force a rebuild from the episodes
    with pytest.raises(DamagedDataError, match=r"episode 2 is damaged: .*--repair"):
        load_demonstrations(three)
    with pytest.raises(DamagedDataError, match="episode 2"):
        collect(config(three, 4))  # appending to a damaged dataset: refused too
    assert path.stat().st_size == 100  # not re-extended with zeros
    assert finished_episodes(three) == [0, 1, 2]

    assert collect(config(three, 3, repair=True)) == [0, 1, 2]
    assert path.stat().st_size == size
    assert torch.equal(read_episode(three, 2)["action"], original)  # the same seed, re-recorded
    assert len(load_demonstrations(three)) == sum(len(read_episode(three, i)) for i in range(3))


@pytest.mark.parametrize("damage", ["meta", "storage_meta", "missing"])
def test_other_damage_is_refused_by_name(three, damage):
    folder = episode_dir(three, 1)
    if damage == "meta":
        (folder / "meta.json").write_text("{not json")
        match = r"000001/meta\.json: not valid JSON"
    elif damage == "storage_meta":
        (folder / "storage_metadata.json").write_text('{"len": 3}')
        match = r"000001/.*meta\.json: entry .* expected 3 rows"
    else:
        (folder / "episode.memmap").unlink()
        match = r"000001/episode\.memmap: missing"
    with pytest.raises(DamagedDataError, match=match):
        read_episode(three, 1)


def test_damaged_merged_buffer_is_rebuilt(three):
    expected = len(merged_storage(three))
    with open(three / "buffer" / "action.memmap", "r+b") as f:
        f.truncate(8)
    storage = merged_storage(three)
    assert len(storage) == expected
    assert torch.equal(
        storage[:]["action"][: len(read_episode(three, 0))], read_episode(three, 0)["action"]
    )


def _collect_process(out, episodes):
    cmd = [sys.executable, "-m", "recat_rl.cli", "collect", "--task", "pick_place"]
    cmd += ["--episodes", str(episodes), "--out", str(out), "--image-size", "16"]
    cmd += ["--no-render-images", "--no-progress"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)


def test_second_collect_into_a_folder_is_refused(tmp_path):
    out = tmp_path / "demos"
    proc = _collect_process(out, 50)
    try:
        deadline = time.time() + 120
        while not finished_episodes(out) and time.time() < deadline:
            time.sleep(0.1)
        assert finished_episodes(out), proc.stderr.read().decode()
        with pytest.raises(ValueError, match="another `recat-rl collect` is writing to"):
            collect(config(out, 60))
    finally:
        proc.kill()
        proc.wait()


def test_readers_wait_for_the_dataset_lock(three):
    """A rebuild by a reader waits while another process holds the dataset lock (an append or
    a rebuild in progress there) instead of rebuilding the same files beside it."""
    (three / "buffer" / "episodes.json").unlink()
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(three)],
        stdout=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    try:
        assert holder.stdout.readline().strip() == b"locked"
        start = time.monotonic()
        storage = merged_storage(three)  # blocks until the holder lets go (after 2 s)
        waited = time.monotonic() - start
    finally:
        holder.wait()
    assert waited > 1.0, waited
    assert len(storage) == sum(len(read_episode(three, i)) for i in range(3))
    assert dataset_stats(three)["action"]["mean"].shape == (8,)


HOLD_LOCK = """
import sys, time
from recat_rl.data.episodes import dataset_lock
with dataset_lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(2)
"""


def test_dataset_lock_is_reentrant_in_a_process(tmp_path):
    with dataset_lock(tmp_path), dataset_lock(tmp_path):
        pass


def test_full_disk_is_an_error_message_not_sigbus(tmp_path):
    """On a 400 KiB tmpfs (needs root, as in CI): the episodes that fit are kept, then a clear
    ``ENOSPC`` error instead of a SIGBUS in the middle of a memory-mapped write."""
    small = tmp_path / "small"
    small.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(small)])
    if mounted.returncode != 0:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        cmd = [sys.executable, "-m", "recat_rl.cli", "collect", "--task", "pick_place"]
        cmd += ["--episodes", "20", "--out", str(small / "d"), "--image-size", "16"]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
        done = subprocess.run([*cmd, "--no-progress"], capture_output=True, text=True, env=env)
        assert done.returncode == 1, done.stderr
        assert done.stderr.startswith("recat-rl collect: disk full: ") and "free" in done.stderr
        kept = finished_episodes(small / "d")
        assert kept and all(len(read_episode(small / "d", i)) > 0 for i in kept)
    finally:
        subprocess.run(["umount", str(small)])
