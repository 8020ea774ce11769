"""A synthetic pretraining corpus in the exact layout of ``experiments.video_corpus`` (shards, meta, manifest).

Frames carry a learnable signal: a bright square at the red cube's cell column and a grey level that follows the
gripper's height, so a linear probe of any encoder can read the labels back, and shuffled labels cannot.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vjepa_wam.data.shards import json_bytes, npy_bytes, write_tar_atomic
from vjepa_wam.core.io import write_json_atomic

SIDE = 64


def frames_and_meta(seed: int, frames: int, probe: bool) -> tuple[np.ndarray, dict]:
    rng = np.random.default_rng(seed)
    cells = {"red": int(rng.integers(4)), "green": int(rng.integers(4))}
    eef = np.zeros((frames, 3))
    eef[:, 2] = 1.0 + np.cumsum(rng.normal(0, 0.02, size=frames))  # only the height varies (and is painted)
    video = np.zeros((frames, SIDE, SIDE, 3), dtype=np.uint8)
    for t in range(frames):
        video[t, :, :, 1] = np.uint8(np.clip(128 + 600 * (eef[t, 2] - 1.0), 0, 255))
        column = cells["red"] * 16
        video[t, 8:40, column : column + 16, 0] = 255
        video[t] = np.clip(video[t] + rng.integers(0, 30, size=video[t].shape), 0, 255)
    objects = [[[0.1 * i, 0.05 * i, 0.82] for i in range(3)] for _ in range(frames)]
    meta = {"seed": seed, "eef": eef.round(4).tolist(), "frame_stride": 4 if probe else 2}
    meta.update(
        {"target": "red", "cells": cells} if probe else {"colours": ["red", "green", "blue"], "objects": objects}
    )
    return video, meta


def write_corpus(root: Path, episodes: int = 6, probe_episodes: int = 20, frames: int = 17) -> Path:
    """``episodes`` corpus and ``probe_episodes`` probe episodes under ``root``; returns ``root``."""
    from vjepa_wam.data.shards import sha256_file

    root.mkdir(parents=True, exist_ok=True)
    manifest: dict = {"format": "vjepa_wam.video_corpus/1", "image_size": SIDE, "date": "2026-12-18"}
    splits = (
        ("corpus", episodes, 5_000_000, frames),
        ("probe", probe_episodes, 6_000_000, 5),
        ("probe_varied", probe_episodes, 7_000_000, 5),
    )
    for split, count, first, length in splits:
        members = []
        for seed in range(first, first + count):
            video, meta = frames_and_meta(seed, length, split != "corpus")
            members += [(f"ep{seed}.frames.npy", npy_bytes(video)), (f"ep{seed}.meta.json", json_bytes(meta))]
        path = root / f"{split}-000000.tar"
        write_tar_atomic(path, members)
        manifest[split] = [{"file": path.name, "sha256": sha256_file(path), "episodes": count, "first_seed": first}]
    write_json_atomic(root / "manifest.json", manifest)
    return root
