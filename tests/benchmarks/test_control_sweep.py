"""The control sweep's bookkeeping: the demo recipe's protocol, which cells run, rows from per-cell JSONL, the table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import control as sweep


def test_control_sweep_reads_the_demo_recipes_rollout_protocol():
    protocol = sweep.rollout_protocol(sweep.REPO / "configs" / "demo.yaml")
    assert protocol["suite"] == "demo" and protocol["episodes_per_task"] == 24
    assert protocol["env_kwargs"] == {"exec_steps": 4} and protocol["control"]["mode"] == "sync_te"


def test_control_sweep_runs_waiting_modes_once_and_everything_else_per_delay():
    run = sweep.cells(["sync", "rtc"], [0, 2, 4], [0, 1])
    assert run == [(0, "sync", 0), (0, "rtc", 0), (0, "rtc", 2), (0, "rtc", 4),
                   (1, "sync", 0), (1, "rtc", 0), (1, "rtc", 2), (1, "rtc", 4)]


def records(cell: str, outcomes: list[tuple[bool, float]]) -> list[dict]:
    return [{"episode_id": f"{cell}/demo/red/{i}", "success": success, "steps": 10 + i, "jerk": jerk, "seconds": 2.0}
            for i, (success, jerk) in enumerate(outcomes)]


def test_control_sweep_rows_pool_seeds_and_mark_reused_rollouts():
    done = (records("rtc_d4_s0", [(True, 0.1), (False, 0.3)]) + records("rtc_d4_s1", [(True, 0.2), (True, 0.2)])
            + records("sync_d0_s0", [(True, 0.0), (True, 0.0)]) + records("sync_d0_s1", [(False, 0.0), (True, 0.0)])
            + records("rtc_d2_s0", [(False, 9.0)]))
    calls = {"rtc_d4_s0": [10, 1.0], "rtc_d4_s1": [30, 2.0]}
    rtc = sweep.row(done, "rtc", 4, [0, 1], exec_steps=4, fps=20, measured_delay=4, policy_calls=calls)
    assert rtc["episodes"] == 4 and rtc["success_rate"] == 0.75
    assert rtc["success_rate_per_seed"] == {"0": 0.5, "1": 1.0} and rtc["jerk"] == pytest.approx(0.2)
    assert rtc["latency_ms"] == 200 and rtc["horizon"] == 4 and rtc["mean_steps"] == 10.5 and "rollouts_of" not in rtc
    assert rtc["policy_ms_per_call"] == 75.0  # 3 s over 40 calls
    sync8 = sweep.row(done, "sync", 8, [0, 1], exec_steps=4, fps=20, measured_delay=0)
    assert sync8["rollouts_of"] == {"mode": "sync", "delay": 0} and sync8["success_rate"] == 0.75
    assert sync8["horizon"] == 4 and sync8["latency_ms"] == 400
    with pytest.raises(ValueError, match="no finished episodes of rtc at d = 2"):
        sweep.row(done, "rtc", 2, [0, 1], exec_steps=4, fps=20, measured_delay=2)
    text = sweep.table([rtc, {**sync8, "mode": "rtc", "delay": 8}], ["rtc"], [4, 8])
    assert text.splitlines()[0] == "| mode | d = 4 (200 ms) | d = 8 (400 ms) |"
    assert text.splitlines()[2] == "| `rtc` | 0.75 ± 0.35 (0.200) | 0.75 ± 0.35 (0.000) |"
    json.dumps([rtc, sync8])  # the rows are JSON


class NoisePolicy:
    """A WAMPolicy stand-in: answers each request with its episode's next noise draw."""

    def __init__(self) -> None:
        from vjepa_wam.policy import EpisodeNoise

        self.noise = EpisodeNoise(0, (4, 2))
        self.seen: list[str] = []

    def act(self, requests):
        self.seen += [r.episode_id for r in requests]
        return list(self.noise.draw([r.episode_id for r in requests]).numpy())


def test_control_sweep_cells_draw_their_own_seeds_noise_under_the_plain_episode_id():
    from vjepa_wam.policy import EpisodeNoise
    from vjepa_wam.sim.base import PolicyRequest

    def request(episode_id):
        return PolicyRequest({"agentview": np.zeros((2, 4, 4, 3), np.uint8)}, np.zeros(8, np.float32), "x", episode_id)

    inner = NoisePolicy()
    policy = sweep.CellPolicy(inner, {"rtc_d4_s1": 1, "sync_d0_s1": 1, "sync_d0_s0": 0})
    a, b, c = policy.act([request("rtc_d4_s1/demo/red/7"), request("sync_d0_s1/demo/red/7"),
                          request("sync_d0_s0/demo/red/7")])
    (a2,) = policy.act([request("rtc_d4_s1/demo/red/7")])
    alone = EpisodeNoise(1, (4, 2))
    np.testing.assert_array_equal(a, alone.draw(["demo/red/7"])[0].numpy())  # as an evaluation with seed 1 alone
    np.testing.assert_array_equal(a2, alone.draw(["demo/red/7"])[0].numpy())  # its second chunk: not b's draw
    np.testing.assert_array_equal(a, b)  # the same noise in every cell of a seed
    assert not np.array_equal(a, c) and set(inner.seen) == {"demo/red/7"}
    with pytest.raises(TypeError, match="seeded EpisodeNoise"):
        sweep.CellPolicy(object(), {})


def test_control_sweep_rewrites_only_the_docs_table(tmp_path, monkeypatch):
    page = tmp_path / "control.md"
    page.write_text(f"intro\n{sweep.TABLE_BEGIN}\nold\n{sweep.TABLE_END}\noutro\n")
    monkeypatch.setattr(sweep, "DOCS", page)
    sweep.write_docs_table("| new |", "header")
    assert page.read_text() == f"intro\n{sweep.TABLE_BEGIN}\nheader\n\n| new |\n{sweep.TABLE_END}\noutro\n"
    page.write_text("no markers")
    with pytest.raises(ValueError, match="no <!-- control-sweep table: begin -->"):
        sweep.write_docs_table("| new |", "header")


def test_control_sweep_records_paths_from_results_on():
    from pathlib import Path

    ckpt = Path("/work/main/results/demo/runs/demo/version_0/checkpoints/last.ckpt")
    assert sweep.shown(ckpt) == "results/demo/runs/demo/version_0/checkpoints/last.ckpt"
    assert sweep.shown(Path("/elsewhere/model.ckpt")) == "/elsewhere/model.ckpt"
