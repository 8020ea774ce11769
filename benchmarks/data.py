"""Data-pipeline throughput and cache sizes on CPU -> benchmarks/results/data_cpu.json.

* samples/s of the joint-training dataloader in cached mode (latent shards) and online mode (episode
  shards -> uint8 clips), loader only and, for online mode, loader + the tiny frozen encoder on CPU;
* the cached-mode loader with the shard reader's ``npy_load`` (cached headers) against plain ``np.load``,
  alternating in one run (``cached_loader_npy_reader``: samples/s and their ratio);
* measured bytes per sample of tiny latent caches at bf16 / fp16 / fp8, and bytes per sample of every
  registered encoder at the LIBERO geometry (2 views x (1 context + 4 future) tubelets), from token counts;
* the disk cost of caching all of LIBERO (1,693 demonstrations, ~273k frames) with vjepa2_1_vitl16.

    python benchmarks/data.py [--episodes 4 --frames 64 --image-size 128 --workers 0 2]
"""

from __future__ import annotations

import argparse
import io
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import machine, write_json
from vjepa_wam.cli import wam_of_configs
from vjepa_wam.models.config import WAMConfig

LIBERO_DEMOS, LIBERO_FRAMES, LIBERO_IMAGE = 1693, 273_000, 128
PRECISION_BYTES = {"bf16": 2, "fp16": 2, "fp8": 1}


def token_bytes(wam: WAMConfig) -> dict:
    """Latent bytes per sample of every registered encoder and precision (context + target tokens only), in the
    token layout of ``wam`` (its views and tubelets; each encoder at its own input size)."""
    from vjepa_wam.encoders import encoder_entry, list_encoders

    rows = {}
    for name in list_encoders():
        c = encoder_entry(name).contract
        tokens = (wam.context_tubelets + wam.future_tubelets) * len(wam.views) * c.grid[0] * c.grid[1]
        rows[name] = {
            "tokens": tokens,
            "dim": c.dim,
            "resolution": c.resolution,
            **{p: tokens * c.dim * b for p, b in PRECISION_BYTES.items()},
        }
    return rows


def libero_estimate(per_sample: dict) -> dict:
    bf16 = per_sample["vjepa2_1_vitl16"]["bf16"]
    raw_frames = LIBERO_FRAMES * 2 * LIBERO_IMAGE * LIBERO_IMAGE * 3
    return {
        "encoder": "vjepa2_1_vitl16",
        "precision": "bf16",
        "demos": LIBERO_DEMOS,
        "frames": LIBERO_FRAMES,
        "bytes_per_sample": bf16,
        "cache_bytes_decision_stride_1": bf16 * LIBERO_FRAMES,
        "cache_bytes_decision_stride_4": bf16 * math.ceil(LIBERO_FRAMES / 4),
        "episode_shards_bytes_npy_128px_2_views": raw_frames,
    }


def throughput(dm, encoder=None, repeats: int = 2) -> float:
    best = 0.0
    for _ in range(repeats):
        start, n = time.perf_counter(), 0
        for batch in dm.train_dataloader():
            if encoder is not None:
                encoder.encode_context(batch["video"], 1)
                encoder.encode_targets(batch["video"], 1)
            n += len(batch["sample_id"])
        best = max(best, n / (time.perf_counter() - start))
    return best


def npy_reader_ab(dm, rounds: int = 3) -> dict:
    """Cached-mode loader samples/s (in process) with the shard reader's ``npy_load`` and with plain ``np.load`` in
    its place, alternating in one run (the machine's drift cancels in the ratio); the arrays are the same."""
    from unittest import mock

    from vjepa_wam.data import latent_cache, streams

    def np_load(data: bytes):
        return np.load(io.BytesIO(data), allow_pickle=False)

    rows: dict[str, list[float]] = {"npy_load": [], "np_load": []}
    for _ in range(rounds):
        rows["npy_load"].append(throughput(dm, repeats=1))
        with mock.patch.object(streams, "npy_load", np_load), mock.patch.object(latent_cache, "npy_load", np_load):
            rows["np_load"].append(throughput(dm, repeats=1))
    ratios = [a / b for a, b in zip(rows["npy_load"], rows["np_load"])]
    return {"samples_per_s": rows, "ratio_per_round": ratios, "ratio_mean": sum(ratios) / len(ratios)}


def prepare(tmp: Path, args: argparse.Namespace, results: dict) -> Path:
    """Synthetic LIBERO-layout dataset + tiny latent caches at every precision; records their sizes."""
    from data_prep.latents import write_latents
    from data_prep.testing import prepare_tiny_libero
    from vjepa_wam.data import latent_cache as lc
    from vjepa_wam.data.samples import SampleSpec

    t0 = time.perf_counter()
    root = prepare_tiny_libero(
        tmp, n_files=args.episodes, n_demos=1, T=args.frames, image_size=args.image_size, encoder=None, shard_size=1
    )
    results["convert_stats_text_s"] = time.perf_counter() - t0
    sizes, speed = {}, {}
    for precision in PRECISION_BYTES:
        t0 = time.perf_counter()
        d = write_latents(
            root, "vjepa2_1_tiny", precision=precision, device="cpu", spec=SampleSpec(chunk=32), batch_size=16
        )
        manifest = lc.load_latent_manifest(d)
        sizes[precision], speed[precision] = (
            manifest["bytes_per_sample"],
            manifest["samples"] / (time.perf_counter() - t0),
        )
    results["samples"] = manifest["samples"]
    results["latent_prep_samples_per_s"] = speed
    results["tiny_cache_bytes_per_sample"] = {"vjepa2_1_tiny": sizes, "latent_shapes": manifest["shapes"]}
    return root


def run(args: argparse.Namespace) -> dict:
    from vjepa_wam.data.datamodules import JointDataModule
    from vjepa_wam.encoders import build_encoder

    results: dict = {"machine": machine() | {"load_average": list(os.getloadavg())}, "config": vars(args).copy()}
    results["loader_samples_per_s"] = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = prepare(Path(tmp), args, results)
        wam = WAMConfig(encoder="vjepa2_1_tiny", text_encoder="tiny_text", chunk=32)
        kwargs = {"root": str(root), "wam": wam, "batch_size": args.batch_size, "shuffle_buffer": 64, "seed": 0}
        encoder = build_encoder("vjepa2_1_tiny")
        for workers in args.workers:
            dm = {name: JointDataModule(latents=mode, augment=aug, num_workers=workers, **kwargs)
                  for name, mode, aug in (("cached_bf16", "cached", False), ("online", "online", False),
                                          ("online_augment", "online", True))}  # fmt: skip
            row = {name: throughput(d) for name, d in dm.items()}
            row["online_plus_tiny_encoder"] = throughput(dm["online"], encoder)
            results["loader_samples_per_s"][f"workers_{workers}"] = row
            if workers == 0:
                results["cached_loader_npy_reader"] = npy_reader_ab(dm["cached_bf16"])
    per_sample = token_bytes(wam_of_configs([str(Path(__file__).resolve().parents[1] / "configs" / "libero.yaml")]))
    results["latent_bytes_per_sample_libero_geometry"] = per_sample
    results["libero_cache_estimate"] = libero_estimate(per_sample)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=4, help="synthetic LIBERO demonstrations")
    parser.add_argument("--frames", type=int, default=64, help="frames per demonstration")
    parser.add_argument("--image-size", type=int, default=128, help="frame side in pixels (LIBERO: 128)")
    parser.add_argument("--batch-size", type=int, default=8, help="samples per batch")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2], help="dataloader worker counts to time")
    parser.add_argument("--out", default="data_cpu.json", help="file name under benchmarks/results/")
    args = parser.parse_args()
    torch.set_num_threads(2)
    path = write_json(args.out, run(args))
    print(path.read_text())


if __name__ == "__main__":
    main()
