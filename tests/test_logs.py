"""What results files record about the code: the commit of the checkout, or nothing."""

import subprocess
from pathlib import Path

from recat_rl.logs import code_version, machine


def test_the_code_version_is_the_checkout_commit_and_says_dirty(tmp_path):
    root = Path(__file__).resolve().parents[1]
    head = subprocess.run(
        ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    version = machine()["code"]
    assert version == code_version() and version.split("-")[0] == head[:12]
    status = ["status", "--porcelain", "--untracked-files=no", "--", ".", ":!benchmarks/results"]
    clean = subprocess.run(
        ["git", "-C", str(root), *status],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    assert version.endswith("-dirty") == bool(clean)
    # a new repository with one commit, then a tracked file changed
    repo = tmp_path / "repo"
    repo.mkdir()
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], check=True)
    (repo / "f.txt").write_text("a")
    (repo / "benchmarks" / "results").mkdir(parents=True)
    (repo / "benchmarks" / "results" / "r.json").write_text("{}")
    subprocess.run([*git, "add", "."], check=True)
    subprocess.run([*git, "commit", "-qm", "one"], check=True)
    assert not code_version(repo).endswith("-dirty")
    (repo / "benchmarks" / "results" / "r.json").write_text('{"new": 1}')
    assert not code_version(repo / "benchmarks").endswith("-dirty")  # an output, not code
    (repo / "f.txt").write_text("b")
    assert code_version(repo / "benchmarks").endswith("-dirty")


def test_outside_a_checkout_the_code_version_is_none(tmp_path):
    assert code_version(tmp_path) is None
