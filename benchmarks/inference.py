"""Median latency of a decision with the cached interface vs the naive sampler (CPU-sized config), the two called in
turn (interleaved) in one run, through the inference core (``InferenceOptions.cached_interface``; its other
switches at their defaults).

The naive sampler reruns the predictor at every Euler step; the cached one runs it once per decision, so the
speed-up approaches ``euler_steps`` when the predictor dominates.  ``max_abs_diff`` compares both with the model's
own ``predict_actions``.  Writes benchmarks/results/inference_cpu.json.

    python benchmarks/inference.py [--repeats 20] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import machine, write_json  # noqa: E402
from vjepa_wam.models import ActionExpertConfig, PredictorConfig, WorldActionModel  # noqa: E402
from vjepa_wam.models.config import WAMConfig  # noqa: E402
from vjepa_wam.models.inference import FastPolicyCore, InferenceOptions  # noqa: E402

# CPU-sized: predictor 4 x 256 over 2 views x 16x16 grid (the tiny V-JEPA 2.1 with 16 px patches at 256 px) x (1 + 4)
# tubelets, expert 4 x 128, chunk 16: the reference token geometry of DROID / real-world at reduced widths; MiniLM's
# prompt width (synthetic prompt features: no encoder runs, the latents are random).
WAM = WAMConfig(
    encoder="vjepa2_1_tiny_p16", image_size=256, text_encoder="minilm_l6", chunk=16,
    predictor=PredictorConfig(depth=4, dim=256, heads=4, head_dim=64, cond_heads=4),
    expert=ActionExpertConfig(depth=4, dim=128, heads=4, head_dim=64, cond_heads=2, mlp_hidden=512),
)  # fmt: skip
TEXT_TOKENS, BATCH = 16, 1


def build() -> tuple[WorldActionModel, tuple]:
    model = WAM.build_model().eval()
    b, enc_dim = BATCH, WAM.encoder_contract().dim
    args = (
        torch.randn(b, model.geometry.context_tokens, enc_dim),
        torch.randn(b, TEXT_TOKENS, WAM.text_dim()),
        torch.ones(b, TEXT_TOKENS, dtype=torch.bool),
        torch.randn(b, WAM.state_dim),
    )
    return model, args


def interleaved_ms(fns: dict, repeats: int, warmup: int = 2) -> dict[str, dict[str, float]]:
    """Median wall time and thread CPU time (ms) of each function, called in turn (one call of each per round, so
    that a machine's drifting speed touches all of them alike).  With one intra-op thread the CPU time is the
    compute alone, what other processes' load on a shared machine does not inflate."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, dict[str, list[float]]] = {name: {"wall": [], "cpu": []} for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            w0, c0 = time.perf_counter(), time.thread_time()
            fn()
            times[name]["cpu"].append((time.thread_time() - c0) * 1e3)
            times[name]["wall"].append((time.perf_counter() - w0) * 1e3)
    return {name: {k: statistics.median(v) for k, v in t.items()} for name, t in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (CPU time is the compute at 1)")
    ap.add_argument("--out", default=None, help="results directory (default benchmarks/results)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    load = [round(x, 2) for x in os.getloadavg()]
    torch.manual_seed(0)
    model, inputs = build()
    noise = torch.randn(BATCH, WAM.chunk, WAM.action_dim)
    steps = WAM.euler_steps
    cores = {name: FastPolicyCore(model, None, InferenceOptions(cached_interface=name == "cached"), euler_steps=steps)
             for name in ("cached", "naive")}
    for core in cores.values():
        core.set_prompt(inputs[1], inputs[2])
    context, state = inputs[0], inputs[3]
    medians = interleaved_ms({name: (lambda c=core: c(context, state, noise)) for name, core in cores.items()},
                             args.repeats)
    cached, naive = medians["cached"]["wall"], medians["naive"]["wall"]
    cached_cpu, naive_cpu = medians["cached"]["cpu"], medians["naive"]["cpu"]
    reference = model.predict_actions(*inputs, steps=steps, noise_BKA=noise)
    diff = max(float((core(context, state, noise) - reference).abs().max()) for core in cores.values())
    payload = {
        "config": {"wam": WAM.to_dict(), "text_tokens": TEXT_TOKENS, "batch": BATCH}, "euler_steps": steps,
        "cached_ms": round(cached, 3), "naive_ms": round(naive, 3),
        "speedup": round(naive / cached, 3), "cached_cpu_ms": round(cached_cpu, 3), "naive_cpu_ms": round(naive_cpu, 3),
        "speedup_cpu_time": round(naive_cpu / cached_cpu, 3), "max_abs_diff": diff, "repeats": args.repeats,
        "threads": torch.get_num_threads(), "load_average_at_start": load, "machine": machine(),
        "command": "python benchmarks/inference.py " + " ".join(sys.argv[1:]),
    }
    path = write_json("inference_cpu.json", payload, args.out)
    print(f"cached {cached:.1f} ms, naive {naive:.1f} ms, speedup {naive / cached:.2f}x wall, "
          f"{naive_cpu / cached_cpu:.2f}x CPU time ({steps} steps) -> {path}")


if __name__ == "__main__":
    main()
