"""Per-dimension action and state statistics of a converted dataset (``vjepa-wam-prep stats``).

Writes ``<root>/stats.json``: for ``actions`` and ``state``, per-dimension mean, std, min, max, q01 and
q99 over every frame of every episode, plus the frame / episode counts and the sha256 of the manifest
they were computed from.  Every shard is checked against the manifest's sha256 as it is read.  The training
stage builds its :class:`vjepa_wam.data.normalization.Normalizer`
from this file and stores it in its checkpoints.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vjepa_wam.data.shards import (
    ACTIONS,
    EPISODE_MEMBERS,
    STATE,
    ShardError,
    iter_records,
    load_manifest,
    npy_load,
)
from vjepa_wam.core.io import write_json_atomic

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


def _shard_arrays(root: Path, shard: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """(actions, state) of every episode of one shard, checked against the shard's sha256 as it streams."""
    path = root / shard["path"]
    out = []
    # drop frames early: only the two small arrays of each record are kept
    for key, parts in iter_records(path, expected=shard["episodes"], sha256=shard["sha256"], require=EPISODE_MEMBERS):
        try:
            out.append((npy_load(parts[ACTIONS]), npy_load(parts[STATE])))
        except ValueError as exc:
            raise ShardError(f"shard {path}: episode {key}: {exc}") from exc
    return out


def compute_stats(root: str | Path, skip_corrupt: bool = False) -> dict:
    """Read the actions and state of every episode shard under ``root`` and write ``root/stats.json``.

    A shard that fails its checksum or cannot be read raises :class:`ShardError` naming it; with ``skip_corrupt``
    it is reported on stderr, left out, and listed under ``skipped_shards``.
    """
    root = Path(root)
    manifest = load_manifest(root)
    actions, state, skipped = [], [], []
    for shard in tqdm(manifest["shards"], desc="stats", unit="shard"):
        try:
            arrays = _shard_arrays(root, shard)
        except ShardError as exc:
            if not skip_corrupt:
                raise
            tqdm.write(f"skipping shard: {exc}", file=sys.stderr)
            skipped.append(shard["path"])
            continue
        actions += [a for a, _ in arrays]
        state += [s for _, s in arrays]
    if not state:
        raise ValueError(f"{root}: no episodes to compute statistics of (the manifest lists {manifest['episodes']})")
    stats = {
        "actions": array_stats(np.concatenate(actions)),
        "state": array_stats(np.concatenate(state)),
        "episodes": len(state),
        "frames": int(sum(len(s) for s in state)),
        "manifest_sha256": hashlib.sha256((root / "manifest.json").read_bytes()).hexdigest(),
        "skipped_shards": skipped,
    }
    write_json_atomic(root / STATS_FILE, stats)
    return stats
