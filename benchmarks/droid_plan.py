"""The DROID-scale plan on paper -> benchmarks/results/droid_plan.json.

No GPU was measured: every GPU rate here is derived from FLOPs (the closed forms of ``benchmarks/flops.py``, on
the model of ``configs/pretrain_droid.yaml`` built on the meta device) at an assumed fraction (``--mfu``) of the
H100 SXM's dense bf16 data-sheet peak.  Dataset size: the LeRobot port ``droid_1.0.1`` (its ``meta/info.json``:
95,600 episodes, 27,612,581 frames per camera at 15 fps); geometry and budget: the paper's DROID recipe (two
256 px views, 15 Hz subsampled to 5 Hz, 1 context + 4 future tubelets, 100,000 steps at batch 192).  Latent bytes
are exact: tokens x width x 2 bytes (bf16).

    python benchmarks/droid_plan.py [--mfu 0.4] [--text-tokens 32]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import machine, write_json
from benchmarks.flops import PEAK_TFLOPS, ViTShape, encoder_context_flops, predictor_flops
from benchmarks.setup import LatencyConfig, build_setup
from vjepa_wam.cli import wam_of_configs

EPISODES, FRAMES, FPS = 95_600, 27_612_581, 15  # lerobot droid_1.0.1 meta/info.json
DECISION_STRIDE = 3  # 15 Hz -> 5 Hz decision steps (configs/pretrain_droid.yaml)
STEPS, BATCH = 100_000, 192  # paper appendix E
DROID_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "pretrain_droid.yaml"


def droid_setup():
    """The model of ``configs/pretrain_droid.yaml`` and its encoder on the meta device (no memory)."""
    return build_setup(LatencyConfig("droid_2view_256px", wam_of_configs([str(DROID_CONFIG)])), "meta")


def plan(mfu: float, text_tokens: int) -> dict:
    setup = droid_setup()
    arch = setup.encoder.vit.arch
    vit = ViTShape(arch.depth, arch.dim, int(arch.dim * arch.mlp_ratio), 3 * arch.tubelet_size * arch.patch_size**2)
    g = setup.model.geometry
    tokens_per_tubelet = g.tokens_per_tubelet // g.views  # per view
    tubelets = g.context_tubelets + g.future_tubelets
    # caching runs both encoder calls per sample: the context pass and the whole-clip target pass
    encode = encoder_context_flops(vit, g.context_tubelets * tokens_per_tubelet, g.views)
    encode += encoder_context_flops(vit, tubelets * tokens_per_tubelet, g.views)
    train = 3 * predictor_flops(setup.model, text_tokens)  # forward + backward (2x) of the predictor, no expert
    peak = dict(PEAK_TFLOPS)["H100"]["bfloat16"] * 1e12
    rate = peak * mfu
    # t = 0, 3, 6, ... in every episode (clips clamped at the ends): ceil(L / 3) each, within one per episode of this
    samples = FRAMES // DECISION_STRIDE
    cached_tokens = g.context_tokens + g.future_tokens
    bytes_per_sample = cached_tokens * arch.dim * 2
    seen = STEPS * BATCH

    def hours(flops_per_sample: float, count: int, gpus: int) -> float:
        return round(flops_per_sample * count / rate / gpus / 3600, 2)

    stages = {
        "cache": {"samples": samples, "tflop_per_sample": encode / 1e12,
                  "samples_per_s_per_gpu": round(rate / encode, 1)},
        "fit_cached": {"samples": seen, "tflop_per_sample": train / 1e12,
                       "samples_per_s_per_gpu": round(rate / train, 1)},
        "fit_online": {"samples": seen, "tflop_per_sample": (train + encode) / 1e12,
                       "samples_per_s_per_gpu": round(rate / (train + encode), 1)},
    }
    for stage in stages.values():
        stage["hours"] = {str(n): hours(stage["tflop_per_sample"] * 1e12, stage["samples"], n) for n in (8, 64)}
    cache_write = bytes_per_sample * stages["cache"]["samples_per_s_per_gpu"]
    return {
        "machine": machine(),
        "source": {"episodes": EPISODES, "frames_per_camera": FRAMES, "fps": FPS, "decision_stride": DECISION_STRIDE,
                   "views": g.views, "resolution": setup.encoder.contract.resolution, "steps": STEPS, "batch": BATCH},
        "assumption": {"gpu": "H100 SXM", "bf16_peak_tflops": peak / 1e12, "mfu": mfu, "text_tokens": text_tokens,
                       "measured": False},
        "cache": {"tokens_per_sample": cached_tokens, "width": arch.dim, "bytes_per_sample_bf16": bytes_per_sample,
                  "total_tb_bf16": round(bytes_per_sample * samples / 1e12, 1),
                  "write_gb_per_s_per_gpu": round(cache_write / 1e9, 2)},
        "epochs_in_budget": round(seen / samples, 2),
        "stages": stages,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mfu", type=float, default=0.4, help="assumed fraction of the bf16 peak reached")
    parser.add_argument("--text-tokens", type=int, default=32, help="T5 prompt tokens per sample")
    args = parser.parse_args()
    payload = plan(args.mfu, args.text_tokens)
    print(payload)
    print(write_json("droid_plan.json", payload))


if __name__ == "__main__":
    main()
