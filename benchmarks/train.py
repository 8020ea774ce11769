"""Training throughput: samples/s of the joint objective (L_action + L_future) with a plain training step.

Each variant builds a fresh model and runs AdamW (lr 1e-4, betas (0.9, 0.95), weight decay 0.01) with
gradient clipping 1.0 on synthetic batches, in one of two latent modes:

* ``cached``: context and target latents come with the batch (the latent cache of ``data_prep``);
* ``online``: the frozen encoder runs on the video clip every step (context call + target call).

Switches: activation checkpointing of the predictor blocks (``PredictorConfig.grad_checkpointing``) and
``torch.compile`` of the repeated blocks (predictor, expert, encoder).  FLOPs of one step (forward +
backward, counted without recomputation, FlopCounterMode) over the step time give the achieved TFLOP/s,
against the device peak.  The wall time of the paper's LIBERO recipe (21,360 steps x 128 samples) on 8
GPUs is estimated from the measured single-device rate, assuming linear data-parallel scaling.

    python benchmarks/train.py --device cpu            # CPU-sized config -> results/train_cpu.json
    python benchmarks/train.py --device cuda           # LIBERO reference config in bf16 autocast

Writes benchmarks/results/train_<device>.json.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import machine, write_json
from benchmarks.flops import count_flops, device_peak_tflops, device_slug, measure_cpu_peak_tflops
from vjepa_wam.core import constants as K
from vjepa_wam.cli import wam_of_configs
from vjepa_wam.models import ActionExpertConfig, PredictorConfig, WorldActionModel
from vjepa_wam.models.config import WAMConfig
from vjepa_wam.models.inference import compile_repeated_blocks

LIBERO_RECIPE = {"steps": 21_360, "global_batch": 128, "gpus": 8}


@dataclass(frozen=True)
class TrainConfig:
    """A benchmarked training setting.

    Args:
        name: label in the JSON.
        wam: the model (encoder and its input size, views, tubelets, chunk, widths, predictor, expert); its text
            encoder fixes only the prompt width here (synthetic prompt features, nothing is loaded).
        text_tokens: padded prompt length (a quarter of it padding in the synthetic masks).
        batch: samples per step on one device.
    """

    name: str
    wam: WAMConfig
    text_tokens: int = 32
    batch: int = 16


REPO = Path(__file__).resolve().parents[1]
# LIBERO reference: the model of configs/libero.yaml (2 views at 224 px (14x14), 1 + 4 tubelets, chunk 32, T5-XXL);
# 16 samples per GPU = the global batch 128 on 8 GPUs.
LIBERO = TrainConfig("libero_reference", wam_of_configs([str(REPO / "configs" / "libero.yaml")]))
CPU = TrainConfig(
    "cpu_2view_64px",
    WAMConfig(
        encoder="vjepa2_1_tiny", text_encoder="minilm_l6", chunk=16,
        predictor=PredictorConfig(depth=4, dim=128, heads=2, head_dim=64, cond_heads=2),
        expert=ActionExpertConfig(depth=4, dim=128, heads=2, head_dim=64, cond_heads=2, mlp_hidden=512),
    ),
    text_tokens=16, batch=4,
)  # fmt: skip
CONFIGS = {c.name: c for c in (LIBERO, CPU)}
# name -> (latent mode, activation checkpointing, torch.compile)
VARIANTS = {
    "cached": ("cached", False, False),
    "cached_ckpt": ("cached", True, False),
    "cached_compile": ("cached", False, True),
    "cached_ckpt_compile": ("cached", True, True),
    "online": ("online", False, False),
    "online_compile": ("online", False, True),
}


def build(config: TrainConfig, device: str, ckpt: bool, seed: int = 0):
    """(model, frozen encoder) of ``config.wam`` on ``device``; ``ckpt``: activation checkpointing of the predictor."""
    wam = dataclasses.replace(config.wam, predictor=dataclasses.replace(config.wam.predictor, grad_checkpointing=ckpt))
    with torch.device(device):  # parameters initialized on the device itself (seconds faster on a GPU)
        encoder = wam.build_encoder(device)
    torch.manual_seed(seed)
    with torch.device(device):
        model = wam.build_model()
    return model.train(), encoder


def synthetic_batch(config: TrainConfig, model: WorldActionModel, encoder, device: str, online: bool) -> dict:
    """One batch in the data pipeline's keys; online batches carry the uint8 clip instead of latents."""
    c, w, g, b = config, config.wam, model.geometry, config.batch
    gen = torch.Generator().manual_seed(1)
    text_mask = torch.ones(b, c.text_tokens, dtype=torch.bool)
    text_mask[:, c.text_tokens - c.text_tokens // 4 :] = False
    batch = {
        K.TEXT_TOKENS: torch.randn(b, c.text_tokens, w.text_dim(), generator=gen),
        K.TEXT_MASK: text_mask,
        K.STATE: torch.randn(b, w.state_dim, generator=gen),
        K.ACTIONS: torch.rand(b, w.chunk, w.action_dim, generator=gen) * 2 - 1,
        K.ACTION_MASK: torch.ones(b, w.chunk, w.action_dim, dtype=torch.bool),
    }
    if online:
        r = encoder.contract.resolution
        frames = encoder.contract.tubelet_size * (g.context_tubelets + g.future_tubelets)
        batch[K.VIDEO] = torch.randint(0, 256, (b, g.views, frames, 3, r, r), generator=gen, dtype=torch.uint8)
    else:
        d = encoder.contract.dim
        batch[K.CONTEXT_LATENTS] = torch.randn(b, g.context_tokens, d, generator=gen)
        batch[K.TARGET_LATENTS] = torch.nn.functional.layer_norm(
            torch.randn(b, g.future_tokens, d, generator=gen), (d,)
        )
    return {k: v.to(device) for k, v in batch.items()}


def make_step(model: WorldActionModel, encoder, amp: bool, device: str):
    """A plain training step: (online: encode) -> joint loss -> backward -> clip 1.0 -> AdamW."""
    fused = device.startswith("cuda")
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.95), weight_decay=0.01, fused=fused)
    autocast = (lambda: torch.autocast(device.split(":")[0], torch.bfloat16)) if amp else contextlib.nullcontext

    def step(batch: dict) -> torch.Tensor:
        with autocast():
            if K.VIDEO in batch:
                batch = dict(batch)
                video = batch.pop(K.VIDEO)
                batch[K.CONTEXT_LATENTS] = encoder.encode_context(video, model.geometry.context_tubelets)
                batch[K.TARGET_LATENTS] = encoder.encode_targets(video, model.geometry.context_tubelets)
            loss = model.loss(batch).total
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        return loss.detach()

    return step


_FLOPS: dict[tuple, int] = {}  # (config name, batch, mode, amp) -> counted FLOPs of one step


def run_variant(name: str, args: argparse.Namespace, peak: float | None) -> dict:
    mode, ckpt, compiled = VARIANTS[name]
    cfg, device, cuda = args.config, args.device, args.device.startswith("cuda")
    gc.collect()
    if cuda:
        torch.cuda.empty_cache()
    model, encoder = build(cfg, device, ckpt)
    batch = synthetic_batch(cfg, model, encoder, device, mode == "online")
    # FLOPs of one step of the same model without recomputation and without compilation (the counter
    # sees eager ops only); checkpointing and compile change the time, not the model FLOPs.
    key = (cfg.name, cfg.batch, mode, args.amp)
    if key not in _FLOPS:
        counted_model, _ = build(cfg, device, False)
        _FLOPS[key] = count_flops(make_step(counted_model, encoder, args.amp, device), batch)[0]
        del counted_model
    flops = _FLOPS[key]
    if compiled:
        compile_repeated_blocks(model)
        compile_repeated_blocks(encoder)
    step = make_step(model, encoder, args.amp, device)
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    losses = [float(step(batch))]  # first step: compilation, allocator warm-up
    first_s = time.perf_counter() - t0
    for _ in range(args.warmup - 1):
        step(batch)
    sync()
    times, start = [], time.perf_counter()
    while len(times) < args.steps:
        t0 = time.perf_counter()
        losses.append(step(batch))
        sync()
        times.append(time.perf_counter() - t0)
        if args.budget_s is not None and len(times) >= 3 and time.perf_counter() - start > args.budget_s:
            break
    step_s = statistics.median(times)
    out = {
        "mode": mode, "activation_checkpointing": ckpt, "compile": compiled, "batch": cfg.batch,
        "timed_steps": len(times), "first_step_s": round(first_s, 3), "step_ms_p50": round(step_s * 1e3, 3),
        "step_ms_mean": round(statistics.fmean(times) * 1e3, 3), "samples_per_s": round(cfg.batch / step_s, 3),
        "tflop_per_step": round(flops / 1e12, 6), "achieved_tflops": round(flops / step_s / 1e12, 4),
        "loss_first_last": [round(float(losses[0]), 4), round(float(losses[-1]), 4)],
    }  # fmt: skip
    if peak:
        out["model_flops_utilization"] = round(out["achieved_tflops"] / peak, 4)
    if cuda:
        out["allocated_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 3)
        out["reserved_gib"] = round(torch.cuda.max_memory_reserved() / 2**30, 3)
    if cfg.name == LIBERO.name:
        r = LIBERO_RECIPE
        hours = r["steps"] * r["global_batch"] / (r["gpus"] * out["samples_per_s"]) / 3600
        out["libero_recipe_hours_on_8_devices"] = round(hours, 3)
    return out


def summarize(variants: dict[str, dict]) -> dict:
    """Ratios of the measured rates: online / cached, checkpointing and compile speed-ups."""
    rate = {n: v["samples_per_s"] for n, v in variants.items() if "samples_per_s" in v}
    pairs = {
        "online_over_cached": ("online", "cached"),
        "ckpt_over_plain": ("cached_ckpt", "cached"),
        "compile_over_eager": ("cached_compile", "cached"),
        "ckpt_compile_over_ckpt": ("cached_ckpt_compile", "cached_ckpt"),
        "online_compile_over_online": ("online_compile", "online"),
    }
    return {k: round(rate[a] / rate[b], 4) for k, (a, b) in pairs.items() if a in rate and b in rate}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu | cuda")
    ap.add_argument("--config", default=None, choices=sorted(CONFIGS), help="default: LIBERO on CUDA, CPU-sized on CPU")
    ap.add_argument("--variants", default=None, help=f"comma-separated subset of {','.join(VARIANTS)}")
    ap.add_argument("--batch", type=int, default=None, help="override the config's per-device batch")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps per variant (the first compiles)")
    ap.add_argument("--steps", type=int, default=10, help="timed steps per variant")
    ap.add_argument("--budget-s", type=float, default=None, help="stop a variant's timed steps after this many seconds")
    ap.add_argument("--threads", type=int, default=None, help="intra-op CPU threads (0: PyTorch's; default 1 on CPU)")
    ap.add_argument("--amp", choices=("auto", "on", "off"), default="auto", help="bf16 autocast (auto: on CUDA only)")
    ap.add_argument("--out", default=None, help="results directory (default benchmarks/results)")
    args = ap.parse_args(argv)
    cuda = args.device.startswith("cuda")
    if cuda and not torch.cuda.is_available():
        ap.error(f"--device {args.device}: no CUDA device is available")
    config = CONFIGS[args.config or (LIBERO.name if cuda else CPU.name)]
    args.threads = (0 if cuda else 1) if args.threads is None else args.threads
    args.config = dataclasses.replace(config, batch=args.batch) if args.batch else config
    args.amp = cuda if args.amp == "auto" else args.amp == "on"  # the paper's recipe: bf16 autocast on GPU
    args.variants = args.variants.split(",") if args.variants else list(VARIANTS)
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {unknown}; choose from {list(VARIANTS)}")
    return args


def main(argv: list[str] | None = None) -> Path:
    args = parse_args(argv)
    args.load = [round(x, 2) for x in os.getloadavg()]  # other jobs on the machine make timings noisy
    if args.threads:
        torch.set_num_threads(args.threads)
    cuda = args.device.startswith("cuda")
    info = machine()
    dtype = "bfloat16" if args.amp else "float32"
    peak = device_peak_tflops(info["gpu"], dtype) if cuda else round(measure_cpu_peak_tflops(getattr(torch, dtype)), 4)
    variants: dict[str, dict] = {}
    for name in args.variants:
        try:
            variants[name] = run_variant(name, args, peak)
        except Exception as err:  # noqa: BLE001 -- e.g. compile unavailable: record it, keep measuring the others
            variants[name] = {"error": f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"}
        print(f"{name}: {variants[name]}", file=sys.stderr, flush=True)
        path = _write(args, info, peak, variants)  # after every variant: a time-out keeps what was measured
    print(f"-> {path}")
    return path


def _write(args: argparse.Namespace, info: dict, peak: float | None, variants: dict[str, dict]) -> Path:
    cuda = args.device.startswith("cuda")
    payload = {
        "config": dataclasses.asdict(args.config), "device": args.device, "machine": info,
        "precision": "bf16 autocast" if args.amp else "fp32", "peak_tflops": peak,
        "peak_source": "data sheet, dense" if cuda else "measured in-process: best 1024^3 matmul in that precision",
        "optimizer": "AdamW lr 1e-4 betas (0.9, 0.95) wd 0.01, grad clip 1.0" + (", fused" if cuda else ""),
        "libero_recipe": LIBERO_RECIPE | {"assumes": "linear data-parallel scaling, no data-loading stalls"},
        "variants": variants, "ratios": summarize(variants), "load_average_at_start": args.load,
    }  # fmt: skip
    return write_json(f"train_{device_slug(info.get('gpu') if cuda else None)}.json", payload, args.out)


if __name__ == "__main__":
    main()
