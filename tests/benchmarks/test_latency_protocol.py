"""The latency protocol's bookkeeping and its end-to-end CPU run (separate processes, JSON), and train.py."""

from __future__ import annotations

import json

import pytest

from benchmarks import latency, train


def test_stats_of_known_times():
    stats = latency._stats([float(t) for t in range(1, 101)])  # 1 .. 100 ms
    assert stats["p50_ms"] == 50.5 and stats["mean_ms"] == 50.5
    assert stats["p95_ms"] == 95.0 and stats["timed_calls"] == 100
    assert (stats["min_ms"], stats["max_ms"]) == (1.0, 100.0)


def test_aggregate_pools_processes_and_takes_memory_maxima():
    runs = [
        {"times_ms": [10.0, 10.0], "first_call_s": 1.0, "allocated_gib": 1.5, "rss_mib": 900.0,
         "max_abs_diff_vs_reference_fp32": 1e-3, "flops": 2e12},
        {"times_ms": [20.0, 20.0], "first_call_s": 0.5, "allocated_gib": 1.7, "rss_mib": 800.0,
         "max_abs_diff_vs_reference_fp32": 2e-3},
        {"error": "RuntimeError: boom"},
    ]  # fmt: skip
    out = latency.aggregate("fast_bf16", runs, {"bfloat16": 1000.0})
    assert out["processes"] == 2 and out["timed_calls"] == 4
    assert out["per_process_mean_ms"] == [10.0, 20.0] and out["mean_ms"] == 15.0
    assert (out["allocated_gib"], out["rss_mib"], out["max_abs_diff_vs_reference_fp32"]) == (1.7, 900.0, 2e-3)
    assert out["tflop_per_decision"] == 2.0
    assert out["achieved_tflops_at_p50"] == pytest.approx(2.0 / 0.015, rel=1e-3)
    assert out["fraction_of_peak_at_p50"] == pytest.approx(2.0 / 0.015 / 1000.0, rel=1e-3)
    assert out["errors_in_some_processes"] == ["RuntimeError: boom"]
    assert latency.aggregate("fast_bf16_graphs", [{"skipped": "needs CUDA"}], {}) == {"skipped": "needs CUDA"}


def test_gains_compare_the_same_run():
    rows = latency.gains({"fast_bf16": {"p50_ms": 10.0}, "fast_bf16_compile": {"p50_ms": 4.0}, "fast_fp32": {}})
    assert rows == [{"optimization": "torch.compile", "before": "fast_bf16", "after": "fast_bf16_compile",
                     "p50_speedup": 2.5}]  # fmt: skip


@pytest.mark.integration
def test_latency_protocol_end_to_end_on_cpu(tmp_path):
    variants = "reference_fp32,fast_fp32,fast_bf16_graphs"
    path = latency.main(["--device", "cpu", "--processes", "2", "--warmup", "1", "--calls", "2", "--threads", "1",
                         "--variants", variants, "--out", str(tmp_path)])  # fmt: skip
    assert path == tmp_path / "latency_cpu.json"
    data = json.loads(path.read_text())
    assert data["protocol"]["processes_done"] == 2 and len(data["config"]["wam"]["views"]) == 3
    ref, fast = data["variants"]["reference_fp32"], data["variants"]["fast_fp32"]
    for v in (ref, fast):
        assert v["processes"] == 2 and v["timed_calls"] == 4
        assert v["p50_ms"] > 0 and v["rss_mib"] > 0 and v["fraction_of_peak_at_p50"] > 0
    assert ref["max_abs_diff_vs_reference_fp32"] == 0.0  # same weights in both processes
    assert fast["max_abs_diff_vs_reference_fp32"] < 1e-4
    assert 0 < fast["tflop_per_decision"] < ref["tflop_per_decision"]
    assert data["variants"]["fast_bf16_graphs"] == {"skipped": "needs CUDA"}
    assert [g["after"] for g in data["gains"]] == ["fast_fp32"]
    flops = data["reference_config_flops"]  # the three-view 256 px reference, counted on the meta device
    assert flops["counted_reference_path_tflop"] == flops["closed_form_tflop"]["total"]
    assert 4.5 < flops["counted_reference_path_tflop"] < 5.0
    assert data["peak_tflops"]["float32"] > 0


@pytest.mark.integration
def test_train_benchmark_on_cpu(tmp_path):
    path = train.main(["--device", "cpu", "--variants", "cached,online", "--warmup", "1", "--steps", "2",
                       "--batch", "2", "--threads", "1", "--out", str(tmp_path)])  # fmt: skip
    data = json.loads(path.read_text())
    cached, online = data["variants"]["cached"], data["variants"]["online"]
    assert cached["timed_steps"] == 2 and cached["samples_per_s"] > 0 and cached["batch"] == 2
    assert online["tflop_per_step"] > cached["tflop_per_step"] > 0  # online adds the encoder's forward passes
    assert data["ratios"]["online_over_cached"] == pytest.approx(
        online["samples_per_s"] / cached["samples_per_s"], rel=1e-2
    )
    assert all(v > 0 for v in cached["loss_first_last"])
