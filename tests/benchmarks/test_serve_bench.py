"""benchmarks/serve.py end to end on a CPU-sized random-init export: both targets' figures in its JSON."""

from __future__ import annotations

import json

import pytest

from benchmarks import serve


@pytest.mark.integration
def test_serve_benchmark_writes_round_trips_and_throughput(tmp_path):
    path = serve.main(["--policy", "cpu", "--calls", "3", "--warmup", "1", "--seconds", "1", "--rounds", "1",
                       "--out", str(tmp_path)])
    assert path == tmp_path / "serve_cpu_cpu.json"
    data = json.loads(path.read_text())
    rt = data["round_trip"]
    assert rt["in_process"]["calls"] == rt["served"]["calls"] == 3
    assert 0 < rt["in_process"]["p50_ms"] <= rt["in_process"]["p95_ms"] and rt["served"]["p50_ms"] > 0
    assert rt["overhead_fraction_of_in_process_p50"] == pytest.approx(
        (rt["served"]["p50_ms"] - rt["in_process"]["p50_ms"]) / rt["in_process"]["p50_ms"], abs=1e-3)
    clients = data["throughput"]["clients"]
    assert set(clients) == {"1", "2", "4"} and all(c["decisions_per_s_median"] > 0 for c in clients.values())
    assert clients["4"]["rounds"][0]["mean_batch"] > 1  # four clients share forward passes
    assert data["views"] == ["head", "left_wrist", "right_wrist"] and data["machine"]["device"] == "cpu"
