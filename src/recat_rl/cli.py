"""The ``recat-rl`` command.

Each subcommand lives in its own module that exposes ``main(argv: list[str]) -> int`` (parsing
its own typed config with ``tyro``); this file only dispatches, so adding a command is one line.

Examples:
    >>> main(["--help"])  # doctest: +ELLIPSIS
    usage: recat-rl ...
    0
"""

from __future__ import annotations

import importlib
import logging
import sys

# name -> ("module:function", one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("recat_rl.data.collect:main", "collect expert demonstrations of a task to disk"),
    "train": ("recat_rl.training.cli:main", "train a policy by imitation of a dataset"),
    "eval": ("recat_rl.evaluation.cli:main", "evaluate a checkpoint: success, stages, latency"),
    "demo": ("recat_rl.demo:main", "collect, train ReCAT and a memoryless policy, compare"),
    "figure": ("recat_rl.evaluation.figure:main", "draw the comparison figure of a table.json"),
    "bench": ("recat_rl.bench:main", "run a benchmark (demo, rules, or benchmarks/<name>.py)"),
    "rules": ("recat_rl.nn.selfcheck:main", "check every memory update rule: chunked vs step"),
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
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its per-buffer INFO lines
    module, func = COMMANDS[name][0].split(":")
    return int(getattr(importlib.import_module(module), func)(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
