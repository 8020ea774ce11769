"""The seeded encoder sweep with shifts: cells, bootstrap intervals, margins, resuming, the JSON's shape."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import shift_sweep
from vjepa_wam.sim.shift import CATEGORIES


def fake_records(p_in: float, p_shift: float, seed: int, per_cell: int = 24) -> list[dict]:
    """Episode records shaped like the demo_shift suite's, with given success probabilities."""
    rng = np.random.default_rng(seed)
    records = [
        {"episode_id": f"demo/red/{i}", "category": "", "success": bool(rng.uniform() < p_in)} for i in range(per_cell)
    ]
    records += [
        {"episode_id": f"demo_shift/{c}/{1 + i % 3}/red/{i}", "category": c, "success": bool(rng.uniform() < p_shift)}
        for c in CATEGORIES
        for i in range(per_cell)
    ]
    return records


def test_a_row_has_every_cell_with_its_seeds_and_a_bootstrap_interval():
    runs = {seed: fake_records(0.8, 0.5, seed) for seed in (7, 8, 9)}
    row = shift_sweep.encoder_row("vjepa2_1_tiny_p16_sim", "vjepa2_1", runs)
    assert row["seeds"] == [7, 8, 9] and set(row["shift"]) == set(CATEGORIES)
    for cell in [row["in_distribution"], row["pooled"], *row["shift"].values()]:
        lo, hi = cell["ci95"]
        assert lo <= cell["success"] <= hi and len(cell["per_seed"]) == 3
        assert cell["success"] == pytest.approx(np.mean(cell["per_seed"]))
    assert row["in_distribution"]["episodes"] == 72 and row["pooled"]["episodes"] == 72 * len(CATEGORIES)
    assert row["in_distribution"]["success"] > row["pooled"]["success"]
    wide = shift_sweep.encoder_row("e", "f", {7: fake_records(0.5, 0.5, 1, per_cell=6)})["in_distribution"]["ci95"]
    narrow = shift_sweep.encoder_row("e", "f", {7: fake_records(0.5, 0.5, 1, per_cell=600)})["in_distribution"]["ci95"]
    assert narrow[1] - narrow[0] < wide[1] - wide[0]  # more episodes, a tighter interval


def test_margins_are_measured_against_the_first_encoder():
    runs = {
        "strong": {s: fake_records(0.9, 0.8, s) for s in (7, 8, 9)},
        "weak": {s: fake_records(0.6, 0.2, 10 + s) for s in (7, 8, 9)},
    }
    result = shift_sweep.sweep_json(runs, {"strong": "a", "weak": "b"}, "cpu", (7, 8, 9), {})
    pooled = result["margins"]["weak"]["pooled"]
    assert result["margins"]["weak"]["reference"] == "strong" and pooled["difference"] > 0.4
    assert pooled["ci95"][0] > 0  # a clear gap: the interval excludes zero
    assert result["complete"] and [r["encoder"] for r in result["rows"]] == ["strong", "weak"]


def test_the_sweep_resumes_and_a_partial_result_says_so(tmp_path):
    calls = []

    def run_one(encoder, seed, plan, run_dir):
        if seed == 8 and encoder == "b" and not calls.count(("b", 8)):
            calls.append((encoder, seed))
            raise KeyboardInterrupt  # interrupted in the middle of the second seed
        calls.append((encoder, seed))
        return fake_records(0.7, 0.4, seed)

    results = tmp_path / "sweep.json"
    with pytest.raises(KeyboardInterrupt):
        shift_sweep.sweep(["a", "b"], "cpu", tmp_path / "runs", results, run_one, {"a": "fa", "b": "fb"})
    partial = json.loads(results.read_text())
    assert not partial["complete"] and [r["seeds"] for r in partial["rows"]] == [[7, 8], [7]]
    assert "partial" in results.with_suffix(".md").read_text()
    done = shift_sweep.sweep(["a", "b"], "cpu", tmp_path / "runs", results, run_one, {"a": "fa", "b": "fb"})
    assert calls == [("a", 7), ("b", 7), ("a", 8), ("b", 8), ("b", 8), ("a", 9), ("b", 9)]  # nothing run twice
    assert done["complete"] and json.loads(results.read_text()) == done
    table = results.with_suffix(".md").read_text().splitlines()
    assert table[2].split(" | ")[3] == "in distribution" and len(table) == 4 + 2


def test_workers_sharing_a_sweep_run_each_seed_once(tmp_path):
    import threading
    import time

    calls = []

    def run_one(encoder, seed, plan, run_dir):
        calls.append((encoder, seed))
        time.sleep(0.05)
        return fake_records(0.6, 0.3, seed)

    results = tmp_path / "sweep.json"
    args = (["a", "b", "c"], "cpu", tmp_path / "runs", results, run_one, {"a": "fa", "b": "fb", "c": "fc"})
    workers = [threading.Thread(target=shift_sweep.sweep, args=args) for _ in range(2)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    assert sorted(calls) == sorted((e, s) for e in "abc" for s in (7, 8, 9))  # every run once, none twice
    final = json.loads(results.read_text())
    assert final["complete"] and [r["seeds"] for r in final["rows"]] == [[7, 8, 9]] * 3


def test_a_claim_is_released_when_its_holder_dies(tmp_path):
    import subprocess
    import sys

    claim = tmp_path / "claim"
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'a'); "
                               "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)", str(claim)],
                              stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with shift_sweep.claimed(claim) as mine:
        assert not mine  # held by the other process
    holder.kill()
    holder.wait()
    with shift_sweep.claimed(claim) as mine:
        assert mine
