"""The control configuration reaches simulator workers (evaluation loop, CLI, callback); RTC prefixes come back."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.sim.fake_envs import TARGET, CountingEnv
from vjepa_wam.callbacks.rollout_eval import RolloutEvaluation
from vjepa_wam.control import ActionPrefix, ControlConfig
from vjepa_wam.sim.evaluate import main, read_results, run_evaluation


class StepPolicy:
    """Row i of a chunk is for step t + i (CountingEnv's state[0] is t); keeps every request."""

    def __init__(self, chunk: int = 12) -> None:
        self.chunk, self.requests = chunk, []

    def act(self, requests):
        self.requests += requests
        return [np.stack([np.arange(int(r.state[0]), int(r.state[0]) + self.chunk), np.zeros(self.chunk),
                          np.ones(self.chunk)], axis=1) for r in requests]


def make_step_policy() -> StepPolicy:
    return StepPolicy()


def test_control_rtc_through_workers_sends_the_running_plan_and_records_jerk(tmp_path):
    episodes = [e for e in CountingEnv.episodes(tasks=["b"], episodes_per_task=4) if e.seed % 2]  # 12 steps each
    policy = StepPolicy()
    summary = run_evaluation(TARGET, {}, episodes, policy, num_workers=2, out_jsonl=tmp_path / "r.jsonl",
                             timeout_s=60, control=ControlConfig(mode="rtc", delay_steps=2, max_guidance=3.0))
    prefixes = [r.prefix for r in policy.requests if r.prefix is not None]
    assert len(policy.requests) == 2 * 3 and len(prefixes) == 2 * 2  # 3 decisions per episode, the first unguided
    for request in policy.requests:
        if request.prefix is not None:
            assert isinstance(request.prefix, ActionPrefix) and request.prefix.frozen_steps == 2
            assert request.prefix.max_guidance == 3.0
            t = int(request.state[0])
            assert request.prefix.actions_PA[:, 0].tolist() == list(range(t, t + 12 - 4))
    records = read_results(tmp_path / "r.jsonl")
    assert [r["jerk"] for r in records] == [0.0, 0.0]  # each step's own ramp action: no second difference
    assert summary.tables["pooled"]["jerk"] == 0.0


def test_control_cli_flag_reaches_the_workers(tmp_path, capsys):
    out = tmp_path / "cli.jsonl"
    main(["run", "--suite", TARGET, "--policy", f"{__name__}:make_step_policy", "--tasks", "b",
          "--episodes-per-task", "2", "--out", str(out), "--control", '{"mode": "async", "latency_ms": 100}'])
    odd = [r for r in read_results(out) if r["seed"] % 2]
    assert odd[0]["steps"] == 12 and odd[0]["jerk"] == 0.0
    with pytest.raises(ValueError, match=r"unknown control settings \['latency'\]"):
        main(["run", "--suite", TARGET, "--policy", f"{__name__}:make_step_policy", "--out", str(out),
              "--control", '{"latency": 100}'])


def test_control_callback_takes_a_control_config(tmp_path):
    callback = RolloutEvaluation(suite="demo", control=ControlConfig(mode="async_te", delay_steps=4))
    assert callback.control.ensembled and callback.control.delay(20) == 4
    assert RolloutEvaluation(suite="demo").control == ControlConfig()  # sync by default
    assert json.dumps(callback.control.to_dict())  # what results.json records


def test_control_can_differ_per_episode_in_one_evaluation(tmp_path):
    episodes = [e for e in CountingEnv.episodes(tasks=["b"], episodes_per_task=4) if e.seed % 2]  # seeds 1, 3
    policy = StepPolicy()
    controls = {1: ControlConfig(mode="sync"), 3: ControlConfig(mode="async", delay_steps=6)}
    run_evaluation(TARGET, {}, episodes, policy, num_workers=1, out_jsonl=tmp_path / "r.jsonl", timeout_s=60,
                   control=lambda episode: controls[episode.seed])
    steps = {e.episode_id: [int(r.state[0]) for r in policy.requests if r.episode_id == e.episode_id]
             for e in episodes}
    assert list(steps.values()) == [[0, 4, 8], [0, 6]]  # a delay above exec_steps: one request every 6 steps
