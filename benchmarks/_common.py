"""Shared helpers of the benchmarks: environment description and atomic JSON results."""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch

from recat_rl.files import write_json_atomic

RESULTS = Path(__file__).parent / "results"


def machine() -> dict:
    """What the numbers were measured on."""
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
    }


def write_results(name: str, payload: dict) -> Path:
    """Write ``benchmarks/results/<name>.json`` atomically (temp file + rename)."""
    path = RESULTS / f"{name}.json"
    write_json_atomic(path, {"machine": machine(), **payload}, indent=2)
    return path
