"""``recat_rl.workers``: pool workers die with the process that started them."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from recat_rl.workers import worker_pool

PARENT = textwrap.dedent(
    """
    import os, sys, time
    from recat_rl.workers import worker_pool

    def write_pid_and_wait(path):
        with open(path, "w") as f:
            f.write(str(os.getpid()))
        time.sleep(120)

    if __name__ == "__main__":
        with worker_pool(1, start_method=sys.argv[2]) as pool:
            pool.submit(write_pid_and_wait, sys.argv[1]).result()
    """
)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie waits to be reaped: it is gone
        return f.read().split(")")[-1].split()[0] != "Z"


@pytest.mark.skipif(
    sys.platform != "linux",
    reason="needs Linux: prctl(PR_SET_PDEATHSIG) is a Linux-only system call",
)
@pytest.mark.parametrize("start_method", ["spawn", "fork"])
def test_a_killed_parent_takes_its_workers_with_it(tmp_path, start_method):
    script, pid_file = tmp_path / "parent.py", tmp_path / "worker.pid"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script), str(pid_file), start_method])
    try:
        deadline = time.monotonic() + 60
        while not (pid_file.exists() and pid_file.read_text()):
            assert time.monotonic() < deadline, "the worker never started"
            assert parent.poll() is None, "the parent exited early"
            time.sleep(0.1)
        worker = int(pid_file.read_text())
        assert _alive(worker)
        parent.send_signal(signal.SIGKILL)  # no cleanup runs in the parent
        parent.wait()
        deadline = time.monotonic() + 10
        while _alive(worker):
            assert time.monotonic() < deadline, f"worker {worker} outlived its killed parent"
            time.sleep(0.1)
    finally:
        parent.kill()
        if pid_file.exists() and pid_file.read_text():
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(pid_file.read_text()), signal.SIGKILL)


def test_a_pool_needs_a_worker():
    with pytest.raises(ValueError, match="workers: expected a positive int, got 0"):
        worker_pool(0)
