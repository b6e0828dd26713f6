"""Fault injection on datasets and runs: kill -9, damaged files, concurrent readers.

Every case runs the real commands (``recat-rl collect`` / ``recat-rl train`` subprocesses, the
library's readers) on a tiny configuration (``pick_place``, 16 px, no rendering, the ``tiny``
preset without cameras) and records an outcome, ``"ok"`` or what went wrong:

* ``kill_collect``: ``collect`` killed with SIGKILL at a random time (0-3 s) after it wrote
  its next episode (in the next episode, the manifest update or the buffer merge), again and
  again, then resumed; at the end the dataset must equal an uninterrupted collection episode for
  episode (actions and states), each attempt recorded once.
* ``kill_train``: ``train`` killed with SIGKILL at a random time after its first checkpoint,
  then resumed with ``--resume``; at the end ``latest`` names the last step, every checkpoint
  loads, and the run's JSON files parse.
* ``damage``: a random file of a random episode truncated (to a random size), deleted, or (JSON
  files) overwritten with garbage; the episode must be refused with
  :class:`~recat_rl.data.episodes.DamagedDataError` naming the file, the file left as it was
  (not re-extended), and ``collect --repair`` must restore the reference episode. Also the
  manifest overwritten with garbage: refused naming ``manifest.json``. Flipped bytes that keep a
  file's size are not detectable (no checksums) and are not tried.
* ``concurrent_readers``: while ``collect`` appends episodes, readers in this process and in
  ``readers`` other processes load the dataset (``load_demonstrations`` + sample,
  ``dataset_stats``, ``EpisodeBatches``) in a loop; no read may fail and the merged buffer must
  end up holding every episode.

    python benchmarks/faults.py                 # the long run: benchmarks/results/faults.json
    python benchmarks/faults.py --quick         # what tests/test_faults.py runs

``tests/test_faults.py`` runs :func:`run_all` with the quick sizes and asserts every outcome.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from recat_rl.data.collect import CollectConfig, collect
from recat_rl.data.dataset import dataset_stats, load_demonstrations
from recat_rl.data.episodes import (
    MANIFEST,
    DamagedDataError,
    episode_dir,
    finished_episodes,
    read_episode,
    read_manifest,
)
from recat_rl.training.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint
from recat_rl.training.data import EpisodeBatches

TASK = ["--task", "pick_place", "--image-size", "16", "--no-render-images", "--no-progress"]
POLICY = ["--policy.preset", "tiny", "--policy.cameras", "--policy.decoder.decoder-steps", "4"]
TRAIN = ["--train.batch-size", "2", "--train.warmup-steps", "1", "--train.log-every", "1"]


@dataclass
class Sizes:
    """How many cases of each kind (and how large)."""

    episodes: int = 6
    kill_collect: int = 4
    kill_train: int = 3
    train_steps: int = 6
    damage: int = 10
    concurrent_episodes: int = 5
    readers: int = 2
    collect_kill_s: float = 3.0
    """``collect`` is killed up to this long after it wrote a new episode (a short collection
    on a quiet machine finishes within a second or two of its first episode)"""


QUICK = Sizes(
    episodes=3, kill_collect=2, kill_train=1, train_steps=4, damage=3, concurrent_episodes=3,
    readers=0, collect_kill_s=0.3,
)  # fmt: skip


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "recat_rl.cli", *args]


def collect_config(out: Path, episodes: int, **kw) -> CollectConfig:
    kw = {"task": "pick_place", "image_size": 16, "render_images": False, "progress": False, **kw}
    return CollectConfig(episodes=episodes, out=str(out), **kw)


def _same_episodes(out: Path, reference: Path) -> str:
    """``"ok"`` when ``out`` holds the reference's episodes exactly, else what differs."""
    if finished_episodes(out) != finished_episodes(reference):
        return f"episodes {finished_episodes(out)} != {finished_episodes(reference)}"
    manifest = read_manifest(out)
    attempts = [e["attempt"] for e in manifest["episodes"]] + manifest["failed_attempts"]
    if sorted(attempts) != list(range(manifest["next_attempt"])):
        return f"attempts recorded {sorted(attempts)}"
    for index in finished_episodes(reference):
        a, b = read_episode(out, index), read_episode(reference, index)
        for key in ("action", ("observation", "state")):
            if not torch.equal(a[key], b[key]):
                return f"episode {index}: {key} differs from the uninterrupted run"
    return "ok"


def _kill_after(proc: subprocess.Popen, ready, delay: float, timeout: float = 300) -> bool:
    """SIGKILL ``proc`` ``delay`` s after ``ready()`` turns true; False if it ended before."""
    deadline = time.time() + timeout
    while not ready() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    end = time.time() + delay
    while time.time() < end and proc.poll() is None:
        time.sleep(0.02)
    killed = proc.poll() is None
    if killed:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return killed


def kill_collect(
    work: Path, reference: Path, rng: random.Random, kills: int, max_delay: float = 3.0
) -> dict:
    out = work / "kill_collect"
    n = len(finished_episodes(reference))
    delays, on_disk = [], []
    for _ in range(kills):
        delay = round(rng.uniform(0.0, max_delay), 2)
        cmd = _cli("collect", *TASK, "--episodes", str(n), "--out", str(out))
        proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        had = len(finished_episodes(out))
        killed = _kill_after(proc, lambda h=had: len(finished_episodes(out)) > h, delay)
        delays.append(delay if killed else None)
        on_disk.append(len(finished_episodes(out)))
        if not killed and proc.returncode != 0:
            return _case("kill_collect", delays, f"collect failed: {proc.stderr.read()[-300:]}")
    collect(collect_config(out, n))
    return _case("kill_collect", {"delays_s": delays, "episodes_on_disk": on_disk},
                 _same_episodes(out, reference))  # fmt: skip


def kill_train(work: Path, data: Path, rng: random.Random, kills: int, steps: int) -> dict:
    run = work / "kill_train"
    base = ["train", "--data", str(data), *POLICY, *TRAIN, "--train.checkpoint-every", "1"]
    base += ["--train.steps", str(steps), "--train.out-dir", str(run)]
    delays, steps_at_kill = [], []
    for i in range(kills):
        delay = round(rng.uniform(0.0, 2.0), 2)
        resume = ["--resume"] if latest_checkpoint(run) is not None else []
        before = latest_checkpoint(run)
        proc = subprocess.Popen(
            _cli(*base, *resume), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        killed = _kill_after(proc, lambda b=before: latest_checkpoint(run) not in (None, b), delay)
        delays.append(delay if killed else None)
        latest = latest_checkpoint(run)
        steps_at_kill.append(None if latest is None else latest.name)
        if not killed and proc.returncode != 0:
            err = proc.stderr.read().decode()[-300:]
            return _case("kill_train", {"kills": i}, f"train exited {proc.returncode}: {err}")
    from recat_rl.cli import main

    rc = main([*base, "--resume"] if latest_checkpoint(run) else base)
    detail = {"delays_s": delays, "latest_after_kill": steps_at_kill}
    if rc != 0:
        return _case("kill_train", detail, f"final resume exited {rc}")
    if load_checkpoint(run).trainer_state["step"] != steps:
        return _case("kill_train", detail, f"latest is {latest_checkpoint(run)}, not step {steps}")
    for folder in list_checkpoints(run):
        load_checkpoint(folder)
    for name in ("run_config.json", "train_config.json", "dataset.json"):
        json.loads((run / name).read_text())
    return _case("kill_train", detail, "ok")


def _damage(path: Path, rng: random.Random) -> str:
    if path.suffix == ".json" and rng.random() < 0.5:
        path.write_bytes(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))))
        return "garbage"
    if rng.random() < 0.2:
        path.unlink()
        return "deleted"
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(rng.randrange(size))
    return "truncated"


def damage(work: Path, reference: Path, rng: random.Random, cases: int) -> list[dict]:
    results = []
    for i in range(cases):
        out = Path(shutil.copytree(reference, work / f"damage_{i}"))
        index = rng.choice(finished_episodes(out))
        folder = episode_dir(out, index)
        files = sorted(p for p in folder.rglob("*") if p.is_file() and p.name != "attempt.json")
        path = rng.choice(files)
        how = _damage(path, rng)
        size = path.stat().st_size if path.exists() else None
        detail = {"episode": index, "file": str(path.relative_to(folder)), "damage": how}
        try:
            read_episode(out, index)
            results.append(_case("damage", detail, "read without an error"))
            continue
        except DamagedDataError as err:
            if str(path) not in str(err):
                results.append(_case("damage", detail, f"error does not name the file: {err}"))
                continue
        if (path.stat().st_size if path.exists() else None) != size:
            results.append(_case("damage", detail, "the damaged file was rewritten by the read"))
            continue
        collect(collect_config(out, len(finished_episodes(reference)), repair=True))
        results.append(_case("damage", detail, _same_episodes(out, reference)))
    out = Path(shutil.copytree(reference, work / "damage_manifest"))
    (out / MANIFEST).write_text("{garbage")
    try:
        collect(collect_config(out, 1))
        outcome = "a garbage manifest was accepted"
    except DamagedDataError as err:
        outcome = "ok" if MANIFEST in str(err) else f"error does not name the manifest: {err}"
    results.append(_case("damage", {"file": MANIFEST, "damage": "garbage"}, outcome))
    return results


READER = """
import logging, os, sys
from recat_rl.data.dataset import dataset_stats, load_demonstrations
from recat_rl.data.episodes import finished_episodes
logging.getLogger("torchrl").setLevel(logging.WARNING)
out, stop = sys.argv[1], sys.argv[2]
reads = 0
while not os.path.exists(stop):
    if finished_episodes(out):
        load_demonstrations(out, batch_size=8, slice_len=4).sample()
        dataset_stats(out)
        reads += 1
print(reads)
"""


def _read_once(out: Path, generator: torch.Generator) -> None:
    load_demonstrations(out, batch_size=8, slice_len=4).sample()
    dataset_stats(out)
    EpisodeBatches(out, 2)(0, generator)


def concurrent_readers(work: Path, episodes: int, readers: int) -> dict:
    out, stop = work / "concurrent", work / "concurrent.stop"
    cmd = _cli("collect", *TASK, "--episodes", str(episodes), "--out", str(out))
    writer = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    others = [
        subprocess.Popen([sys.executable, "-c", READER, str(out), str(stop)], env=_env(),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for _ in range(readers)
    ]  # fmt: skip
    reads, failure, generator = 0, None, torch.Generator().manual_seed(0)
    while writer.poll() is None and failure is None:
        if finished_episodes(out):
            try:
                _read_once(out, generator)
                reads += 1
            except Exception as err:
                failure = f"in-process reader: {type(err).__name__}: {err}"
        else:
            time.sleep(0.05)
    writer.wait()
    stop.touch()
    other_reads = []
    for proc in others:
        stdout, stderr = proc.communicate()
        if proc.returncode != 0 and failure is None:
            failure = f"reader process: {stderr.decode()[-300:]}"
        other_reads.append(int(stdout.decode().split()[-1]) if proc.returncode == 0 else None)
    if writer.returncode != 0 and failure is None:
        failure = f"collect exited {writer.returncode}: {writer.stderr.read().decode()[-300:]}"
    if failure is None:
        _read_once(out, generator)
        merged = json.loads((out / "buffer" / "episodes.json").read_text())
        if merged != finished_episodes(out) or len(merged) != episodes:
            failure = f"merged buffer holds {merged}, the folder {finished_episodes(out)}"
    detail = {"reads_in_process": reads, "reads_other_processes": other_reads}
    return _case("concurrent_readers", detail, failure or "ok")


def _case(name: str, detail, outcome: str) -> dict:
    return {"case": name, "detail": detail, "outcome": outcome}


def run_all(work: Path, sizes: Sizes, seed: int = 0) -> list[dict]:
    """Every case at ``sizes``, in the folder ``work``; the list of case records."""
    rng = random.Random(seed)
    reference = work / "reference"
    collect(collect_config(reference, sizes.episodes))
    results = [kill_collect(work, reference, rng, sizes.kill_collect, sizes.collect_kill_s)]
    results.append(kill_train(work, reference, rng, sizes.kill_train, sizes.train_steps))
    results += damage(work, reference, rng, sizes.damage)
    results.append(concurrent_readers(work, sizes.concurrent_episodes, sizes.readers))
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="the sizes of tests/test_faults.py")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sizes = QUICK if args.quick else Sizes()
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as work:
        results = run_all(Path(work), sizes, args.seed)
    seconds = time.perf_counter() - start
    print(f"{'case':<20} {'outcome':<10} detail")
    for r in results:
        print(f"{r['case']:<20} {r['outcome'][:60]:<10} {json.dumps(r['detail'])[:90]}")
    ok = sum(r["outcome"] == "ok" for r in results)
    print(f"{ok}/{len(results)} cases ok in {seconds:.0f} s")
    if args.quick:
        return
    sys.path.insert(0, str(Path(__file__).parent))
    from _common import write_results

    summary = {"cases": len(results), "ok": ok, "failed": len(results) - ok}
    payload = {"sizes": asdict(sizes), "seed": args.seed, "seconds": seconds, **summary}
    print(f"wrote {write_results('faults', {**payload, 'results': results})}")


if __name__ == "__main__":
    main()
