"""``recat-rl figure``: the comparison figure of a study from its results file.

Reads a ``table.json`` (``recat-rl bench table``, ``recat-rl demo``: the stage-wise counts of
every method) or a ``demo.json`` (``recat-rl bench demo``: success rates only, drawn as one
success column) and draws :func:`~recat_rl.evaluation.media.plot_stages`: every method's
stage-wise bars on one axis with their Wilson intervals, titled with the file and the run it
came from (:func:`~recat_rl.evaluation.report.results_title`). The README's figure is made so:

    recat-rl figure benchmarks/results/demo.json --out docs/comparison.png

Examples:
    >>> import json, os, tempfile
    >>> folder = tempfile.mkdtemp()
    >>> results = os.path.join(folder, "demo.json")
    >>> with open(results, "w") as f:
    ...     json.dump({"config": {"episodes": 10}, "success": {"recat": {"count": 0.7},
    ...                "no_memory": {"count": 0.1}}}, f)
    >>> main([results, "--out", os.path.join(folder, "comparison.png")])  # doctest: +ELLIPSIS
    comparison figure: .../comparison.png
    0
    >>> os.path.getsize(os.path.join(folder, "comparison.png")) > 0
    True
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import tyro

from recat_rl.evaluation.media import plot_stages
from recat_rl.evaluation.report import results_aggregated, results_title


@dataclasses.dataclass(frozen=True)
class FigureConfig:
    """Draw the comparison figure of a results file."""

    results: tyro.conf.Positional[str]
    """a table.json or demo.json"""
    out: str | None = None
    """the PNG to write (default: comparison.png next to the results file)"""


def main(argv: list[str] | None = None) -> int:
    config = tyro.cli(FigureConfig, args=argv, prog="recat-rl figure", description=__doc__)
    source = Path(config.results)
    out = Path(config.out) if config.out else source.with_name("comparison.png")
    try:
        results = json.loads(source.read_text())
        path = plot_stages(results_aggregated(results), out, title=results_title(results, source))
    except (ValueError, FileNotFoundError, json.JSONDecodeError) as err:
        print(f"recat-rl figure: {err}", file=sys.stderr)
        return 2
    print(f"comparison figure: {path}")
    return 0
