"""The ``recat-rl`` command.

Each subcommand lives in its own module that exposes ``main(argv: list[str]) -> int`` (parsing
its own typed config with ``tyro``); this file only dispatches, so adding a command is one line.

Errors are answered here, the same way for every command: bad input (``ValueError``,
``FileNotFoundError``, raised by the library's checks) is one line on stderr and exit status 2;
a full disk (``OSError`` ``ENOSPC``) and a diverging run (``FloatingPointError``) are one line
and status 1. Anything else is a bug and keeps its traceback.

Examples:
    >>> main(["--help"])  # doctest: +ELLIPSIS
    usage: recat-rl ...
    0
    >>> import contextlib, io
    >>> err = io.StringIO()
    >>> with contextlib.redirect_stderr(err):
    ...     main(["collect", "--episodes", "0"])
    2
    >>> print(err.getvalue().strip())
    recat-rl collect: episodes: expected a positive int, got 0
"""

from __future__ import annotations

import errno
import importlib
import sys

from recat_rl.logs import quiet_torchrl

# name -> ("module:function", one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("recat_rl.data.collect:main", "collect expert demonstrations of a task to disk"),
    "train": ("recat_rl.training.cli:main", "train a policy by imitation of a dataset"),
    "eval": ("recat_rl.evaluation.cli:main", "evaluate a checkpoint: success, stages, latency"),
    "demo": ("recat_rl.demo:main", "collect, train ReCAT and a memoryless policy, compare"),
    "probe": ("recat_rl.evaluation.probe_cli:main", "probe what a policy's memory holds (m vs z)"),
    "figure": ("recat_rl.evaluation.figure:main", "draw the comparison figure of a table.json"),
    "bench": ("recat_rl.bench:main", "run a benchmark (demo, rules, or benchmarks/<name>.py)"),
    "rules": (
        "recat_rl.nn.mixers.selfcheck:main",
        "check every memory update rule: chunked vs step",
    ),
    "serve": ("recat_rl.serving.cli:main", "serve a checkpoint to robots: one memory session each"),
}


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = [
        "usage: recat-rl <command> [options]   (recat-rl <command> --help for options)",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(
            f"recat-rl: unknown command {name!r}; expected one of {sorted(COMMANDS)}",
            file=sys.stderr,
        )
        return 2
    module, func = COMMANDS[name][0].split(":")
    try:
        with quiet_torchrl():  # its per-buffer INFO lines would break the progress bars
            return int(getattr(importlib.import_module(module), func)(rest) or 0)
    except (ValueError, FileNotFoundError) as err:
        return _fail(name, err, 2)
    except FloatingPointError as err:
        return _fail(name, err, 1)
    except OSError as err:
        if err.errno != errno.ENOSPC:
            raise
        return _fail(name, f"disk full: {err.strerror or err}", 1)


def _fail(name: str, err: object, status: int) -> int:
    print(f"recat-rl {name}: {err}", file=sys.stderr)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
