"""`make bench-data` runs end to end on a miniature data set (it once failed for weeks with nobody running it)."""

from __future__ import annotations

import argparse

import pytest

from benchmarks import data as bench


@pytest.mark.integration
def test_bench_data_runs_and_reports_both_npy_readers(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    args = argparse.Namespace(episodes=2, frames=40, image_size=32, batch_size=4, workers=[0], out="unused.json")
    results = bench.run(args)
    assert results["samples"] > 0
    loader = results["loader_samples_per_s"]["workers_0"]
    assert set(loader) == {"cached_bf16", "online", "online_augment", "online_plus_tiny_encoder"}
    assert all(v > 0 for v in loader.values())
    ab = results["cached_loader_npy_reader"]
    assert len(ab["samples_per_s"]["npy_load"]) == len(ab["samples_per_s"]["np_load"]) == len(ab["ratio_per_round"])
    assert all(r > 0 for r in ab["ratio_per_round"])
    assert set(results["tiny_cache_bytes_per_sample"]["vjepa2_1_tiny"]) == {"bf16", "fp16", "fp8"}
