"""Helpers shared by the benchmarks: machine description and atomic JSON output."""

from __future__ import annotations

import datetime as _dt
import os
import platform
from pathlib import Path

from vjepa_wam.core.io import write_json_atomic

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    import torch

    info = {
        "date": _dt.date.today().isoformat(),
        "torch": torch.__version__,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "device": "cpu",
    }
    if torch.cuda.is_available():
        info["device"] = "cuda"
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def write_json(name: str, payload: dict, directory: Path | None = None) -> Path:
    """Write ``payload`` to results/<name> atomically; returns the path."""
    directory = Path(directory or RESULTS)
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / name
    return write_json_atomic(path, payload, indent=2, sort_keys=False)
