"""Clips per second of ``encode_context`` and ``encode_targets`` for every tiny encoder family on CPU.

Clip: batch 4, 2 views, 10 frames (1 context + 4 future tubelets) at 64 px: the reference token geometry
at the tiny variants' 8x8 grid.  Median (and best) of ``--repeats`` timed calls after 2 warm-up calls;
the 1-minute load average is recorded because the CPU may be shared.  The tiny variants differ in width
and depth, so the numbers measure the shared machinery (preprocess, per-view batching, token dropping,
LayerNorm) and each family's code path, not the full-size encoders.
Writes benchmarks/results/encoders_cpu.json.

    python benchmarks/encoders.py [--repeats 10]
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import machine, write_json  # noqa: E402
from vjepa_wam.encoders import build_encoder, encoder_entry, parameter_count, tiny_encoders  # noqa: E402

CLIP = {"batch": 4, "views": 2, "frames": 10, "side": 64}
CONTEXT_TUBELETS = 1  # of the clip's 5 tubelets (10 frames), 1 is context: the recipe's split


def _clips_per_s(fn, clip: torch.Tensor, repeats: int) -> tuple[float, float]:
    """(median, best) clips per second over ``repeats`` timed calls after 2 warm-up calls."""
    for _ in range(2):
        fn(clip)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(clip)
        times.append(time.perf_counter() - start)
    return round(clip.shape[0] / statistics.median(times), 1), round(clip.shape[0] / min(times), 1)


def run(repeats: int) -> dict:
    g = torch.Generator().manual_seed(0)
    c = CLIP
    clip = torch.randint(0, 256, (c["batch"], c["views"], c["frames"], 3, c["side"], c["side"]), generator=g)
    clip = clip.to(torch.uint8)
    encoders = {n: build_encoder(n) for n in tiny_encoders()}
    for enc in encoders.values():  # one untimed pass over all: lazy library and thread-pool start-up
        enc.encode_targets(clip, CONTEXT_TUBELETS)
    results, load_before = {}, os.getloadavg()[0]
    for name, enc in encoders.items():
        context = functools.partial(enc.encode_context, context_tubelets=CONTEXT_TUBELETS)
        targets = functools.partial(enc.encode_targets, context_tubelets=CONTEXT_TUBELETS)
        ctx_median, ctx_best = _clips_per_s(context, clip, repeats)
        tgt_median, tgt_best = _clips_per_s(targets, clip, repeats)
        results[name] = {
            "family": encoder_entry(name).family,
            "params": parameter_count(enc),
            "dim": enc.contract.dim,
            "context_tokens": enc.encode_context(clip, CONTEXT_TUBELETS).shape[1],
            "target_tokens": enc.encode_targets(clip, CONTEXT_TUBELETS).shape[1],
            "encode_context_clips_per_s": ctx_median,
            "encode_targets_clips_per_s": tgt_median,
            "encode_context_clips_per_s_best": ctx_best,
            "encode_targets_clips_per_s_best": tgt_best,
        }
        print(f"{name:<20} context {ctx_median:>8.1f} (best {ctx_best:>8.1f}) clips/s   "
              f"targets {tgt_median:>8.1f} (best {tgt_best:>8.1f}) clips/s")  # fmt: skip
    # the machine may be shared: the 1-minute load average tells how much the numbers can be trusted
    load = {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)}
    return {"machine": machine(), "load_average_1min": load, "clip": dict(c), "repeats": repeats, "results": results}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10, help="timed calls per measurement (median reported)")
    args = ap.parse_args()
    print(write_json("encoders_cpu.json", run(args.repeats)))


if __name__ == "__main__":
    main()
