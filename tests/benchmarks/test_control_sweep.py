"""The control sweep's bookkeeping: the demo recipe's protocol, which cells run, rows from per-cell JSONL, the table."""

from __future__ import annotations

import json

import pytest

from benchmarks import control as sweep
from vjepa_wam.sim.evaluate import append_result


def test_control_sweep_reads_the_demo_recipes_rollout_protocol():
    protocol = sweep.rollout_protocol(sweep.REPO / "configs" / "demo.yaml")
    assert protocol["suite"] == "demo" and protocol["episodes_per_task"] == 12
    assert protocol["env_kwargs"] == {"exec_steps": 4} and protocol["control"]["mode"] == "sync_te"


def test_control_sweep_runs_waiting_modes_once_and_everything_else_per_delay():
    run = sweep.cells(["sync", "rtc"], [0, 2, 4], [0, 1])
    assert run == [(0, "sync", 0), (0, "rtc", 0), (0, "rtc", 2), (0, "rtc", 4),
                   (1, "sync", 0), (1, "rtc", 0), (1, "rtc", 2), (1, "rtc", 4)]


def write_cell(out, name: str, outcomes: list[tuple[bool, float]]) -> None:
    for i, (success, jerk) in enumerate(outcomes):
        append_result(out / f"{name}.jsonl", {"episode_id": f"demo/red/{i}", "success": success, "steps": 10 + i,
                                              "jerk": jerk})


def test_control_sweep_rows_pool_seeds_and_mark_reused_rollouts(tmp_path):
    write_cell(tmp_path, "rtc_d4_s0", [(True, 0.1), (False, 0.3)])
    write_cell(tmp_path, "rtc_d4_s1", [(True, 0.2), (True, 0.2)])
    write_cell(tmp_path, "sync_d0_s0", [(True, 0.0), (True, 0.0)])
    write_cell(tmp_path, "sync_d0_s1", [(False, 0.0), (True, 0.0)])
    timing = {"rtc_d4_s0": 10.0, "rtc_d4_s1": 12.5, "sync_d0_s0": 3.0, "sync_d0_s1": 4.0}
    rtc = sweep.row(tmp_path, "rtc", 4, [0, 1], exec_steps=4, fps=20, timing=timing, measured_delay=4)
    assert rtc["episodes"] == 4 and rtc["success_rate"] == 0.75
    assert rtc["success_rate_per_seed"] == {"0": 0.5, "1": 1.0} and rtc["jerk"] == pytest.approx(0.2)
    assert rtc["latency_ms"] == 200 and rtc["horizon"] == 4 and rtc["seconds"] == 22.5 and "rollouts_of" not in rtc
    sync8 = sweep.row(tmp_path, "sync", 8, [0, 1], exec_steps=4, fps=20, timing=timing, measured_delay=0)
    assert sync8["rollouts_of"] == {"mode": "sync", "delay": 0} and sync8["success_rate"] == 0.75
    assert sync8["horizon"] == 4 and sync8["latency_ms"] == 400
    text = sweep.table([rtc, {**sync8, "mode": "rtc", "delay": 8}], ["rtc"], [4, 8])
    assert text.splitlines()[0] == "| mode | d = 4 (200 ms) | d = 8 (400 ms) |"
    assert text.splitlines()[2] == "| `rtc` | 0.75 ± 0.35 (0.200) | 0.75 ± 0.35 (0.000) |"
    json.dumps([rtc, sync8])  # the rows are JSON


def test_control_sweep_rewrites_only_the_docs_table(tmp_path, monkeypatch):
    page = tmp_path / "control.md"
    page.write_text(f"intro\n{sweep.TABLE_BEGIN}\nold\n{sweep.TABLE_END}\noutro\n")
    monkeypatch.setattr(sweep, "DOCS", page)
    sweep.write_docs_table("| new |", "header")
    assert page.read_text() == f"intro\n{sweep.TABLE_BEGIN}\nheader\n\n| new |\n{sweep.TABLE_END}\noutro\n"
    page.write_text("no markers")
    with pytest.raises(ValueError, match="no <!-- control-sweep table: begin -->"):
        sweep.write_docs_table("| new |", "header")
