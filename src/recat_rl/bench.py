"""``recat-rl bench <name>``: run a benchmark.

``demo`` (the end-to-end demo, see :mod:`recat_rl.demo`), ``table`` (the paper-style results
table of every method on the memory tasks, ``--quick`` for 2 CPU cores, see
:mod:`recat_rl.study`), ``instructions`` (one policy per method on instructions that set the
count and the wait, with stage tables per instruction, ``--quick`` too), ``ablations`` (the
paper's ablations with the same protocol, ``--quick`` too) and ``rules`` (the
update-rule self-check) are built in; any other name runs ``benchmarks/<name>.py`` of a source checkout
(for example ``recat-rl bench memory_rules --quick``), which writes
``benchmarks/results/<name>.json``. The ``benchmarks/`` folder is the one of the source
checkout this package is imported from, so the command works from any directory.

Examples:
    >>> benchmarks_dir().name, (benchmarks_dir() / "_common.py").exists()
    ('benchmarks', True)
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

BUILT_IN = {
    "demo": "recat_rl.demo:bench",
    "table": "recat_rl.study:bench",
    "instructions": "recat_rl.study:bench_instructions",
    "ablations": "recat_rl.study:bench_ablations",
    "rules": "recat_rl.nn.mixers.selfcheck:main",
}


def benchmarks_dir() -> Path:
    """``benchmarks/`` of the source checkout holding this package (``src/recat_rl/..``)."""
    return Path(__file__).resolve().parents[2] / "benchmarks"


def _scripts() -> list[str]:
    return sorted(p.stem for p in benchmarks_dir().glob("[!_]*.py"))


def main(argv: list[str] | None = None) -> int:
    argv = list(argv or [])
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        print("available:", ", ".join(sorted(BUILT_IN) + _scripts()))
        return 0
    name, rest = argv[0], argv[1:]
    if name in BUILT_IN:
        import importlib

        module, func = BUILT_IN[name].split(":")
        return int(getattr(importlib.import_module(module), func)(rest) or 0)
    script = benchmarks_dir() / f"{name}.py"
    if not script.exists():
        raise ValueError(
            f"unknown benchmark {name!r}; expected one of {sorted(BUILT_IN) + _scripts()} "
            f"(scripts of {benchmarks_dir()})"
        )
    sys.argv = [str(script), *rest]
    sys.path.insert(0, str(script.parent))
    runpy.run_path(str(script), run_name="__main__")
    return 0
