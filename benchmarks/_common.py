"""Shared helpers of the benchmarks: environment description and atomic JSON results."""

from __future__ import annotations

from pathlib import Path

from recat_rl.files import write_json_atomic
from recat_rl.logs import machine

RESULTS = Path(__file__).parent / "results"


def write_results(name: str, payload: dict) -> Path:
    """Write ``benchmarks/results/<name>.json`` atomically (temp file + rename)."""
    path = RESULTS / f"{name}.json"
    write_json_atomic(path, {"machine": machine(), **payload}, indent=2)
    return path
