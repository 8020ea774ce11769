"""Workers, faults, resume, sharding and the CLI of the evaluation loop (CountingEnv in subprocesses)."""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import psutil
import pytest

from vjepa_wam.sim.evaluate import main, merge_results, read_results, run_evaluation, shard_episodes, summarize

from .fake_envs import TARGET, ConstantPolicy, CountingEnv


def test_results_jsonl_tables_and_batched_rounds(tmp_path):
    episodes = CountingEnv.episodes(episodes_per_task=3)
    policy = ConstantPolicy()
    summary = run_evaluation(TARGET, {}, episodes, policy, num_workers=2, out_jsonl=tmp_path / "r.jsonl", timeout_s=60)
    records = read_results(tmp_path / "r.jsonl")
    assert sorted(r["episode_id"] for r in records) == sorted(e.episode_id for e in episodes)
    by_id = {r["episode_id"]: r for r in records}
    assert by_id["count/a/000"]["success"] and by_id["count/a/000"]["steps"] == 6
    assert by_id["count/b/001"]["failure_reason"] == "max_steps" and by_id["count/b/001"]["steps"] == 12
    assert by_id["count/b/001"]["instruction"] == "b task"  # the worker built an env per task kwargs
    assert summary.tables["pooled"]["success_rate"] == 4 / 6
    assert summary.tables["per_category"]["odd"]["success_rate"] == 0.0
    assert summary.tables["per_task"]["count/a"]["episodes"] == 3
    assert max(len(b) for b in policy.batches) == 2  # both workers answered in one policy call


class KillingPolicy(ConstantPolicy):
    """Kills the worker serving ``victim`` when that episode asks for its second chunk."""

    def __init__(self, victim: str) -> None:
        super().__init__()
        self.victim, self.seen = victim, 0

    def act(self, requests):
        for request in requests:
            if request.episode_id == self.victim:
                self.seen += 1
                if self.seen == 2:
                    (child,) = psutil.Process().children()
                    os.kill(child.pid, signal.SIGKILL)
        return super().act(requests)


def test_killed_worker_fails_its_episode_and_is_replaced(tmp_path):
    episodes = CountingEnv.episodes(tasks=["a"], episodes_per_task=4)
    summary = run_evaluation(TARGET, {}, episodes, KillingPolicy("count/a/001"), num_workers=1,
                             out_jsonl=tmp_path / "r.jsonl", timeout_s=60)
    by_id = {r["episode_id"]: r for r in summary.records}
    assert not by_id["count/a/001"]["success"]
    assert "worker crashed" in by_id["count/a/001"]["failure_reason"] and "-9" in by_id["count/a/001"]["failure_reason"]
    assert by_id["count/a/002"]["success"] and by_id["count/a/003"]["failure_reason"] == "max_steps"  # recovered
    assert len(summary.records) == 4


@pytest.mark.integration
def test_hung_worker_times_out_and_env_errors_fail_only_their_episode(tmp_path):
    episodes = CountingEnv.episodes(tasks=["a"], episodes_per_task=4)
    summary = run_evaluation(TARGET, {"hang_seed": 1, "error_seed": 2}, episodes, ConstantPolicy(), num_workers=1,
                             out_jsonl=tmp_path / "r.jsonl", timeout_s=4.0)
    by_id = {r["episode_id"]: r for r in summary.records}
    assert by_id["count/a/001"]["failure_reason"] == "timeout: no reply within 4s"
    assert by_id["count/a/002"]["failure_reason"] == "episode error: RuntimeError: simulated physics blow-up"
    assert by_id["count/a/000"]["success"] and by_id["count/a/003"]["failure_reason"] == "max_steps"


def test_resume_skips_finished_episodes_and_repairs_a_torn_line(tmp_path):
    episodes = CountingEnv.episodes(tasks=["a"], episodes_per_task=4)
    out = tmp_path / "r.jsonl"
    first = ConstantPolicy()
    run_evaluation(TARGET, {}, episodes[:2], first, num_workers=1, out_jsonl=out, timeout_s=60)
    with open(out, "a") as handle:
        handle.write('{"episode_id": "count/a/002", "succ')  # an interrupted write
    second = ConstantPolicy()
    summary = run_evaluation(TARGET, {}, episodes, second, num_workers=2, out_jsonl=out, timeout_s=60)
    asked = {episode for batch in second.batches for episode in batch}
    assert asked == {"count/a/002", "count/a/003"}
    assert [r["episode_id"] for r in read_results(out)].count("count/a/000") == 1
    assert summary.tables["pooled"]["episodes"] == 4


def test_shards_merge_to_the_unsharded_tables(tmp_path):
    episodes = CountingEnv.episodes(episodes_per_task=3)
    shards = [shard_episodes(episodes, i, 3) for i in range(3)]
    assert sorted(e.episode_id for s in shards for e in s) == sorted(e.episode_id for e in episodes)
    assert shard_episodes(episodes, 1, 3) == shard_episodes(list(episodes), 1, 3)  # deterministic
    whole = run_evaluation(TARGET, {}, episodes, ConstantPolicy(), num_workers=2, out_jsonl=tmp_path / "all.jsonl")
    for i, shard in enumerate(shards):
        run_evaluation(TARGET, {}, shard, ConstantPolicy(), num_workers=1, out_jsonl=tmp_path / f"s{i}.jsonl")
    merged = merge_results([tmp_path / f"s{i}.jsonl" for i in range(3)])
    assert merged == whole.tables == merge_results([tmp_path / "all.jsonl"])
    assert merged["per_suite"]["count"]["task_mean"] == merged["pooled"]["success_rate"]


def test_summarize_macro_and_pooled_differ_with_unequal_tasks():
    records = [{"episode_id": str(i), "suite": "s", "task": "a" if i < 3 else "b", "category": "", "success": i == 0}
               for i in range(4)]
    tables = summarize(records)
    assert tables["pooled"]["success_rate"] == 0.25
    assert np.isclose(tables["per_suite"]["s"]["task_mean"], (1 / 3 + 0) / 2)


def test_cli_run_and_merge(tmp_path):
    out = tmp_path / "cli.jsonl"
    tables = main(["run", "--suite", TARGET, "--policy", f"{ConstantPolicy.__module__}:make_policy",
                   "--tasks", "a", "--episodes-per-task", "4", "--shard", "1/2", "--out", str(out)])
    assert tables["pooled"]["episodes"] == 2
    assert sorted(r["episode_id"] for r in read_results(out)) == ["count/a/002", "count/a/003"]
    assert json.loads(out.with_suffix(".tables.json").read_text()) == tables
    merged = main(["merge", str(out), "--out", str(tmp_path / "t.json")])
    assert merged == tables and json.loads((tmp_path / "t.json").read_text()) == tables


class FailingPolicy(ConstantPolicy):
    def act(self, requests):
        raise RuntimeError("policy bug")


def test_a_policy_error_propagates_and_workers_exit_promptly(tmp_path):
    start = time.monotonic()
    with pytest.raises(RuntimeError, match="policy bug"):
        run_evaluation(TARGET, {}, CountingEnv.episodes(episodes_per_task=2), FailingPolicy(), num_workers=2,
                       out_jsonl=tmp_path / "r.jsonl")
    assert time.monotonic() - start < 20  # no worker left waiting for actions until the close timeout
    assert not psutil.Process().children()
