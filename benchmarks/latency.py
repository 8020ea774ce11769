"""Deployment-latency protocol of the paper (appendix "Action-Prediction Inference Profiling Protocol").

The action-prediction core (frozen-encoder context pass + one predictor pass + 10 Euler steps of the
expert; text embedding cached; sensor I/O, resizing and normalization excluded) at batch 1 on synthetic
three-view inputs, in ``--processes`` separate OS processes (subprocesses of this script), each running
every variant with ``--warmup`` warm-up + ``--calls`` timed calls.  Reported per variant: mean / P50 / P95
latency, allocated and reserved accelerator memory (peaks), resident memory (RSS), FLOPs per decision
(counted, FlopCounterMode) and the fraction of the device's peak they reach at the P50 latency, and the
max abs difference of the actions to the fp32 reference path (same weights, same noise).  Variants are
the reference code path and the optimized :class:`FastPolicyCore` switch by switch, so each
optimization's gain is measured in the same run (``gains`` in the JSON).

    python benchmarks/latency.py                       # CUDA: reference config; CPU: the CPU-sized config
    python benchmarks/latency.py --device cpu --calls 20 --warmup 3
    python benchmarks/flops.py                         # FLOPs of the reference config only

Writes benchmarks/results/latency_<device>.json (device = cpu | h100 | h200 | CUDA name slug).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import machine, write_json
from benchmarks.flops import (
    count_flops,
    device_peak_tflops,
    device_slug,
    measure_cpu_peak_tflops,
    setup_decision_flops,
)
from benchmarks.setup import CONFIGS, CPU, REFERENCE, build_setup
from vjepa_wam.models.inference import DTYPES, FastPolicyCore, InferenceOptions
from vjepa_wam.core.io import write_text_atomic


@dataclass(frozen=True)
class Variant:
    """A benchmarked path: the model-zoo reference (``options`` None) or the optimized core."""

    dtype: str
    options: InferenceOptions | None = None
    cuda_only: bool = False


_BF16 = InferenceOptions(dtype="bfloat16")
VARIANTS: dict[str, Variant] = {
    "reference_fp32": Variant("float32"),
    "reference_bf16": Variant("bfloat16"),
    "fast_fp32": Variant("float32", InferenceOptions()),
    "fast_bf16_unfused_sdpa": Variant("bfloat16", _BF16.replace(sdpa="math")),
    "fast_bf16_uncached_interface": Variant("bfloat16", _BF16.replace(cached_interface=False)),
    "fast_bf16_no_rewrites": Variant(
        "bfloat16", _BF16.replace(cache_prompt=False, precompute_time=False, skip_future_head=False)
    ),
    "fast_bf16": Variant("bfloat16", _BF16),
    "fast_bf16_compile": Variant("bfloat16", _BF16.replace(compile=True)),
    "fast_bf16_graphs": Variant("bfloat16", _BF16.replace(cuda_graphs=True), cuda_only=True),
    "fast_bf16_compile_graphs": Variant("bfloat16", _BF16.replace(compile=True, cuda_graphs=True), cuda_only=True),
}
# (optimization, before, after): the speed-up of each switch, measured in the same run.
GAINS = [
    ("bf16 weights (reference code)", "reference_fp32", "reference_bf16"),
    ("exact rewrites, fp32 (prompt cache, time schedule, skipped head, KV buffers)", "reference_fp32", "fast_fp32"),
    ("bf16 weights (optimized core)", "fast_fp32", "fast_bf16"),
    ("prompt cache + precomputed time schedule + skipped future head", "fast_bf16_no_rewrites", "fast_bf16"),
    ("fused SDPA kernels", "fast_bf16_unfused_sdpa", "fast_bf16"),
    ("cached interface", "fast_bf16_uncached_interface", "fast_bf16"),
    ("torch.compile", "fast_bf16", "fast_bf16_compile"),
    ("CUDA graphs", "fast_bf16", "fast_bf16_graphs"),
    ("CUDA graphs on top of torch.compile", "fast_bf16_compile", "fast_bf16_compile_graphs"),
]


# -- one worker process ----------------------------------------------------------------------------------
def _rss_mib() -> float:
    try:
        import psutil

        return psutil.Process().memory_info().rss / 2**20
    except ImportError:  # bare machines: /proc
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _time_calls(fn: Callable, sync: Callable, warmup: int, calls: int, budget_s: float | None) -> dict:
    """First call (compilation / capture) timed apart, warm-up, then timed calls (>= 3 under a budget)."""
    t0 = time.perf_counter()
    fn()
    sync()
    first_s = time.perf_counter() - t0
    for _ in range(max(warmup - 1, 0)):
        fn()
    sync()
    times, start = [], time.perf_counter()
    while len(times) < calls:
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
        if budget_s is not None and len(times) >= 3 and time.perf_counter() - start > budget_s:
            break
    return {"first_call_s": round(first_s, 3), "times_ms": [round(t, 4) for t in times]}


def run_variant(name: str, args: argparse.Namespace, reference_BKA: torch.Tensor | None) -> dict:
    """Build, warm up and time one variant in this process."""
    variant, device = VARIANTS[name], args.device
    cuda = device.startswith("cuda")
    if variant.cuda_only and not cuda:
        return {"skipped": "needs CUDA"}
    gc.collect()
    if cuda:
        torch.cuda.empty_cache()
    setup = build_setup(CONFIGS[args.config], device).to(DTYPES[variant.dtype])
    flops = None
    if args.count_flops:  # before compilation: compiled / graphed code is not seen by the counter
        eager = variant.options and variant.options.replace(compile=False, cuda_graphs=False)
        flops = count_flops(setup.reference_call() if eager is None else setup.fast_call(eager)[0])[0]
    if variant.options is None:
        fn, core = setup.reference_call(), None
    else:
        fn, core = setup.fast_call(variant.options)
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    if cuda:
        sync()
        torch.cuda.reset_peak_memory_stats()
    result = _time_calls(fn, sync, args.warmup, args.calls, args.budget_s)
    actions = fn().float().cpu()
    if cuda:
        result["allocated_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 3)
        result["reserved_gib"] = round(torch.cuda.max_memory_reserved() / 2**30, 3)
    result["rss_mib"] = round(_rss_mib(), 1)
    if reference_BKA is not None:
        result["max_abs_diff_vs_reference_fp32"] = float((actions - reference_BKA).abs().max())
    if core is not None and core.graph_note:
        result["note"] = core.graph_note
    if flops is not None:
        result["flops"] = flops
    return result


def worker(args: argparse.Namespace) -> None:
    if args.threads:
        torch.set_num_threads(args.threads)
    ref = build_setup(CONFIGS[args.config], args.device)
    reference_BKA = ref.reference_call()().float().cpu()
    del ref
    out = {"machine": machine(), "variants": {}}
    for name in args.variants:
        try:
            out["variants"][name] = run_variant(name, args, reference_BKA)
        except Exception as err:  # noqa: BLE001 -- one failing variant (e.g. compile) must not hide the rest
            out["variants"][name] = {"error": f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"}
        print(f"  [{os.getpid()}] {name}: {_short(out['variants'][name])}", file=sys.stderr, flush=True)
        write_text_atomic(args.result, json.dumps(out))  # after every variant: a killed worker keeps its results


def _short(r: dict) -> str:
    if "times_ms" not in r:
        return r.get("error") or r.get("skipped", "")
    return (
        f"p50 {statistics.median(r['times_ms']):.2f} ms over {len(r['times_ms'])} calls (first {r['first_call_s']} s)"
    )


# -- the orchestrator ------------------------------------------------------------------------------------
def _stats(times_ms: list[float]) -> dict:
    ordered = sorted(times_ms)
    p95 = ordered[min(len(ordered) - 1, round(0.95 * (len(ordered) - 1)))]
    return {
        "mean_ms": round(statistics.fmean(ordered), 3), "p50_ms": round(statistics.median(ordered), 3),
        "p95_ms": round(p95, 3), "min_ms": round(ordered[0], 3), "max_ms": round(ordered[-1], 3),
        "std_ms": round(statistics.pstdev(ordered), 3), "timed_calls": len(ordered),
    }  # fmt: skip


def aggregate(name: str, runs: list[dict], peaks: dict[str, float | None]) -> dict:
    """Pool the timed calls of every process; memory is the max over processes."""
    ok = [r for r in runs if "times_ms" in r]
    if not ok:
        return {k: runs[0][k] for k in ("error", "skipped") if k in runs[0]} if runs else {"error": "no process ran"}
    out = _stats([t for r in ok for t in r["times_ms"]])
    out["processes"] = len(ok)
    out["per_process_mean_ms"] = [round(statistics.fmean(r["times_ms"]), 3) for r in ok]
    out["first_call_s"] = [r["first_call_s"] for r in ok]
    for key in ("allocated_gib", "reserved_gib", "rss_mib", "max_abs_diff_vs_reference_fp32"):
        if key in ok[0]:
            out[key] = max(r[key] for r in ok)
    flops = next((r["flops"] for r in ok if "flops" in r), None)
    if flops is not None:
        out["tflop_per_decision"] = round(flops / 1e12, 6)
        out["achieved_tflops_at_p50"] = round(flops / (out["p50_ms"] / 1e3) / 1e12, 4)
        peak = peaks.get(VARIANTS[name].dtype)
        if peak:
            out["fraction_of_peak_at_p50"] = round(out["achieved_tflops_at_p50"] / peak, 5)
    notes = sorted({r["note"] for r in ok if "note" in r})
    if notes:
        out["notes"] = notes
    errors = [r["error"] for r in runs if "error" in r]
    if errors:
        out["errors_in_some_processes"] = errors
    return out


def gains(variants: dict[str, dict]) -> list[dict]:
    rows = []
    for label, before, after in GAINS:
        b, a = variants.get(before, {}), variants.get(after, {})
        if "p50_ms" in b and "p50_ms" in a:
            rows.append({"optimization": label, "before": before, "after": after,
                         "p50_speedup": round(b["p50_ms"] / a["p50_ms"], 3)})  # fmt: skip
    return rows


def reference_config_flops() -> dict:
    """The reference three-view 256 px decision counted on the meta device (no memory, any machine)."""
    setup = build_setup(REFERENCE, "meta")
    core = FastPolicyCore(setup.model, setup.encoder, InferenceOptions(), euler_steps=setup.config.wam.euler_steps)
    core.set_prompt(setup.text_BLE, None)  # all tokens valid (a mask cannot be inspected on the meta device)

    def fast() -> torch.Tensor:
        return core(setup.pixels_XCTHW, setup.state_BS, setup.noise_BKA)

    return {
        "config": dataclasses.asdict(REFERENCE),
        "counted_reference_path_tflop": round(count_flops(setup.reference_call())[0] / 1e12, 4),
        "counted_optimized_path_tflop": round(count_flops(fast)[0] / 1e12, 4),
        "closed_form_tflop": {k: round(v / 1e12, 4) for k, v in setup_decision_flops(setup).items()},
    }


def _run_worker(cmd: list[str], timeout_s: float) -> int | str:
    """Run one worker; a time-out or a SIGTERM of this process kills it (it may hold the device)."""
    proc = subprocess.Popen(cmd)
    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return f"a time-out ({timeout_s:.0f} s)"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        signal.signal(signal.SIGTERM, previous)


def spawn_workers(args: argparse.Namespace, on_result: Callable[[list[dict]], None]) -> list[dict]:
    """``--processes`` fresh interpreters, one after the other (never two on the device at once)."""
    results: list[dict] = []
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for p in range(args.processes):
            path = Path(tmp) / f"worker{p}.json"
            cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--result", str(path),
                   "--config", args.config, "--device", args.device, "--variants", ",".join(args.variants),
                   "--warmup", str(args.warmup), "--calls", str(args.calls),
                   "--threads", str(args.threads)]  # fmt: skip
            cmd += ["--budget-s", str(args.budget_s)] if args.budget_s is not None else []
            cmd += ["--count-flops"] if p == 0 else []
            print(f"process {p + 1}/{args.processes}", file=sys.stderr, flush=True)
            left = None if args.total_timeout_s is None else args.total_timeout_s - (time.perf_counter() - started)
            code = _run_worker(cmd, args.process_timeout_s if left is None else min(args.process_timeout_s, left))
            result = json.loads(path.read_text()) if path.exists() else {"variants": {}}
            if code != 0:
                result["error"] = f"worker process {p} ended with {code}"  # the variants it finished are kept
            results.append(result)
            on_result(results)
    return results


def markdown_table(variants: dict[str, dict]) -> str:
    keys = ("mean_ms", "p50_ms", "p95_ms", "allocated_gib", "reserved_gib", "rss_mib", "tflop_per_decision",
            "fraction_of_peak_at_p50", "max_abs_diff_vs_reference_fp32")  # fmt: skip
    head = "| variant | mean ms | P50 ms | P95 ms | alloc GiB | resv. GiB | RSS MiB | TFLOP | frac. peak | max diff |"
    rows = [head, "|" + "---|" * 10]
    for name, v in variants.items():
        if "p50_ms" not in v:
            rows.append(f"| {name} | {v.get('error') or v.get('skipped')} |" + " |" * 8)
            continue
        cells = [v.get(k, "-") for k in keys]
        rows.append(f"| {name} | " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(rows)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu | cuda")
    ap.add_argument(
        "--config", default=None, choices=sorted(CONFIGS), help="default: reference on CUDA, CPU-sized on CPU"
    )
    ap.add_argument("--variants", default=None, help=f"comma-separated subset of {','.join(VARIANTS)}")
    ap.add_argument("--processes", type=int, default=3, help="separate OS processes (paper: 3)")
    ap.add_argument("--warmup", type=int, default=10, help="warm-up calls per variant and process (paper: 10)")
    ap.add_argument("--calls", type=int, default=100, help="timed calls per variant and process (paper: 100)")
    ap.add_argument("--budget-s", type=float, default=None, help="stop a variant's timed calls after this many seconds")
    ap.add_argument(
        "--threads", type=int, default=None,
        help="intra-op CPU threads per worker (0: PyTorch's default; default 1 on CPU, where two threads of small "
        "ops stall whenever another process holds a core of a shared machine)",
    )  # fmt: skip
    ap.add_argument("--process-timeout-s", type=float, default=1800.0, help="kill a worker running longer")
    ap.add_argument("--total-timeout-s", type=float, default=None, help="kill the last worker at this deadline")
    ap.add_argument("--out", default=None, help="results directory (default benchmarks/results)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--result", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--count-flops", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    cuda = args.device.startswith("cuda")
    if cuda and not torch.cuda.is_available():
        ap.error(f"--device {args.device}: no CUDA device is available")
    args.config = args.config or (REFERENCE.name if cuda else CPU.name)
    args.threads = (0 if cuda else 1) if args.threads is None else args.threads
    args.variants = args.variants.split(",") if isinstance(args.variants, str) else list(VARIANTS)
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {unknown}; choose from {list(VARIANTS)}")
    return args


def report(args: argparse.Namespace, runs: list[dict], extra: dict) -> tuple[Path, dict]:
    """Aggregate the processes run so far and write the JSON (after every process: a time-out keeps them)."""
    cuda = args.device.startswith("cuda")
    info = next((r["machine"] for r in runs if "machine" in r), None) or machine()
    gpu = info.get("gpu")
    peaks = {d: device_peak_tflops(gpu, d) for d in ("float32", "bfloat16")} if cuda else extra["cpu_peaks"]
    variants = {n: aggregate(n, [r.get("variants", {}).get(n, r) for r in runs], peaks) for n in args.variants}
    payload = {
        "protocol": {"processes": args.processes, "processes_done": len(runs), "warmup": args.warmup,
                     "calls": args.calls, "budget_s": args.budget_s, "batch": 1, "euler_steps": 10,
                     "excluded": "sensor I/O, decoding, resizing, normalization, host-to-device copy"},
        "config": dataclasses.asdict(CONFIGS[args.config]), "device": args.device, "machine": info,
        "peak_tflops": peaks,
        "peak_source": "data sheet, dense" if cuda else "measured: best fp32 / bf16 1024^3 matmul, workers' threads",
        "variants": variants, "gains": gains(variants),
        "reference_config_flops": extra["reference_config_flops"],
        "wall_s": round(time.perf_counter() - extra["started"], 1),
        "load_average_at_start": extra["load"],  # other jobs on the machine: timings are only as quiet as this
    }  # fmt: skip
    return write_json(f"latency_{device_slug(gpu if cuda else None)}.json", payload, args.out), variants


def main(argv: list[str] | None = None) -> Path | None:
    args = parse_args(argv)
    if args.worker:
        worker(args)
        return None
    if args.threads:  # the measured CPU peak uses the workers' thread count
        torch.set_num_threads(args.threads)
    extra = {
        "started": time.perf_counter(), "load": [round(x, 2) for x in os.getloadavg()],
        "reference_config_flops": reference_config_flops(),
        "cpu_peaks": {} if args.device.startswith("cuda") else {
            d: round(measure_cpu_peak_tflops(DTYPES[d]), 4) for d in ("float32", "bfloat16")},
    }  # fmt: skip
    runs = spawn_workers(args, lambda done: report(args, done, extra))
    path, variants = report(args, runs, extra)
    print(markdown_table(variants))
    print(f"-> {path}")
    return path


if __name__ == "__main__":
    main()
