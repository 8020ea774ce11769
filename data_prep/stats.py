"""Per-dimension action and state statistics of a converted dataset (``vjepa-wam-prep stats``).

Writes ``<root>/stats.json``: for ``actions`` and ``state``, per-dimension mean, std, min, max, q01 and
q99 over every frame of every episode, plus the frame / episode counts and the sha256 of the manifest
they were computed from.  The training stage builds its :class:`vjepa_wam.data.normalization.Normalizer`
from this file and stores it in its checkpoints.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vjepa_wam.data.shards import ACTIONS, STATE, iter_records, load_manifest, npy_load
from vjepa_wam.io import write_json_atomic

STATS_FILE = "stats.json"


def array_stats(x_ND: np.ndarray) -> dict[str, list[float]]:
    """mean, std, min, max, q01, q99 over the first axis (float64 accumulation)."""
    x = x_ND.astype(np.float64)
    if x.shape[0] == 0:
        raise ValueError("cannot compute statistics of zero frames")
    q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "min": x.min(0).tolist(),
        "max": x.max(0).tolist(),
        "q01": q01.tolist(),
        "q99": q99.tolist(),
    }


def compute_stats(root: str | Path) -> dict:
    """Read the actions and state of every episode shard under ``root`` and write ``root/stats.json``."""
    root = Path(root)
    manifest = load_manifest(root)
    actions, state = [], []
    for shard in tqdm(manifest["shards"], desc="stats", unit="shard"):
        # drop frames early: only the two small arrays of each record are kept
        for _, parts in iter_records(root / shard["path"], expected=shard["episodes"]):
            actions.append(npy_load(parts[ACTIONS]))
            state.append(npy_load(parts[STATE]))
    if not state:
        raise ValueError(f"{root}: the manifest lists no episodes")
    stats = {
        "actions": array_stats(np.concatenate(actions)),
        "state": array_stats(np.concatenate(state)),
        "episodes": len(state),
        "frames": int(sum(len(s) for s in state)),
        "manifest_sha256": hashlib.sha256((root / "manifest.json").read_bytes()).hexdigest(),
    }
    write_json_atomic(root / STATS_FILE, stats)
    return stats
