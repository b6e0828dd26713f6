"""Worker processes that die with their parent.

A killed benchmark or study (``kill``, a closed terminal, an out-of-memory kill) leaves its
``ProcessPoolExecutor`` workers running on: they finish their training run, holding the CPUs that
the rerun (which resumes) needs and skewing its frames/s. :func:`worker_pool` gives pools whose
workers ask the kernel for ``SIGKILL`` when the process that started them exits (Linux
``prctl(PR_SET_PDEATHSIG)``; elsewhere the workers behave as before).

Examples:
    >>> with worker_pool(1) as pool:
    ...     pool.submit(sum, [1, 2, 3]).result()
    6
"""

from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing
import os
import signal
import sys
from concurrent.futures import ProcessPoolExecutor

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent_pid: int) -> None:
    """In a worker: have the kernel send ``SIGKILL`` when the parent exits (Linux), and exit at
    once if the parent ``parent_pid`` is already gone (it died before the request)."""
    if sys.platform != "linux":
        return
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent_pid:
        os._exit(1)


def worker_pool(workers: int, start_method: str = "spawn") -> ProcessPoolExecutor:
    """A ``ProcessPoolExecutor`` of ``workers`` processes (started with ``start_method``; spawn:
    no forked torch threads) that die with this process; see the module docstring."""
    if workers < 1:
        raise ValueError(f"workers: expected a positive int, got {workers}")
    return ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context(start_method),
        initializer=die_with_parent,
        initargs=(os.getpid(),),
    )
