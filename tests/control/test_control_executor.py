"""Chunk execution: temporal ensembling, simulated inference delay in run_episode, ordering under a slow policy."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from tests.sim.fake_envs import CountingEnv
from vjepa_wam.control import ChunkExecutor, ControlConfig, TemporalEnsemble, action_jerk
from vjepa_wam.control.config import PREFIX_KEY
from vjepa_wam.serve.robot import RobotLoop
from vjepa_wam.policy.request import PolicyRequest
from vjepa_wam.sim.base import EpisodeSpec, run_episode


def test_control_ensemble_blends_every_stored_prediction_of_a_step_oldest_heaviest():
    ensemble = TemporalEnsemble(decay=0.5)
    k, a = 6, 2
    ensemble.add(0, np.full((k, a), 1.0))
    np.testing.assert_allclose(ensemble.action(1), [1.0, 1.0])  # nothing older: the chunk itself
    ensemble.add(2, np.full((k, a), 3.0))
    w = np.exp(-0.5 * np.arange(2))  # oldest first
    np.testing.assert_allclose(ensemble.action(3), np.full(a, (w @ [1.0, 3.0]) / w.sum()))
    ensemble.add(4, np.full((k, a), 7.0))
    w = np.exp(-0.5 * np.arange(3))
    np.testing.assert_allclose(ensemble.action(5), np.full(a, (w @ [1.0, 3.0, 7.0]) / w.sum()))
    np.testing.assert_allclose(ensemble.action(6), np.full(a, (w[:2] @ [3.0, 7.0]) / w[:2].sum()))  # first expired
    with pytest.raises(ValueError, match="no stored chunk predicts step 10"):
        ensemble.action(10)
    with pytest.raises(ValueError, match="decay must be a finite number"):
        TemporalEnsemble(float("nan"))


def test_control_ensemble_with_a_negative_decay_weighs_the_newest_chunk_most():
    ensemble = TemporalEnsemble(decay=-1.0)
    ensemble.add(0, np.full((6, 1), 1.0))
    ensemble.add(2, np.full((6, 1), 3.0))
    w = np.exp(np.arange(2.0))  # oldest first: 1, e
    np.testing.assert_allclose(ensemble.action(3), (w @ [1.0, 3.0]) / w.sum())
    assert ensemble.action(3)[0] > 2.0  # nearer the newer chunk's 3 than the plain mean


def step_chunk(request, k: int = 16) -> np.ndarray:
    """A chunk whose row i is (step it is for, step it was requested at, gripper): CountingEnv's state[0] is t."""
    t = int(request.state[0])
    return np.stack([np.arange(t, t + k), np.full(k, t), np.ones(k)], axis=1).astype(np.float64)


def run(control: ControlConfig | None, max_steps: int = 24, exec_steps: int = 4, k: int = 16):
    env = CountingEnv(max_steps=max_steps, exec_steps=exec_steps, past_offset=2, success_at=10**6)
    requests = []

    def act(request):
        requests.append(request)
        return step_chunk(request, k)

    outcome = run_episode(env, EpisodeSpec("e", "count", "a", seed=1), act, control=control)
    return env, requests, outcome


@pytest.mark.parametrize("mode", ["sync", "sync_te", "async", "async_te", "rtc"])
@pytest.mark.parametrize("delay", [0, 2, 4, 6])
def test_control_every_mode_executes_each_step_its_own_action_in_order(mode, delay):
    env, _, outcome = run(ControlConfig(mode=mode, delay_steps=delay))
    executed = np.stack(env.actions)
    np.testing.assert_allclose(executed[:, 0], np.arange(24), rtol=1e-12)  # never a stale or a future action
    assert outcome.steps == 24
    assert outcome.jerk == pytest.approx(action_jerk(executed[:, :2]))  # the binarized gripper is left out


def test_control_delay_keeps_the_previous_plan_running_while_a_request_is_in_flight():
    env, requests, _ = run(ControlConfig(mode="async", delay_steps=2))
    plan_of_step = np.stack(env.actions)[:, 1].tolist()
    # requests at 0, 4, 8, ...; the first chunk is waited for, every later one takes over 2 steps after its request
    assert plan_of_step == [0] * 6 + [4] * 4 + [8] * 4 + [12] * 4 + [16] * 4 + [20] * 2
    assert [int(r.state[0]) for r in requests] == [0, 4, 8, 12, 16, 20]  # each with the observation of its step
    assert [int(r.frames["cam"][1, 0, 0, 0]) for r in requests] == [0, 4, 8, 12, 16, 20]
    assert all(r.prefix is None for r in requests)

    env, requests, _ = run(ControlConfig(mode="sync", delay_steps=2))  # the world waits: the delay does not enter
    assert np.stack(env.actions)[:, 1].tolist() == [t - t % 4 for t in range(24)]


def test_control_a_delay_above_exec_steps_keeps_one_request_in_flight():
    env, requests, _ = run(ControlConfig(mode="async", delay_steps=6))
    assert [int(r.state[0]) for r in requests] == [0, 6, 12, 18]  # every max(exec_steps, delay) steps
    assert np.stack(env.actions)[:, 1].tolist() == [0] * 12 + [6] * 6 + [12] * 6
    with pytest.raises(ValueError, match=r"expected \(K >= 12"):
        run(ControlConfig(mode="async", delay_steps=6), k=10)


def test_control_async_without_delay_is_sync_and_latency_sets_the_delay():
    sync_env, _, _ = run(ControlConfig(mode="sync"))
    async_env, _, _ = run(ControlConfig(mode="async", delay_steps=0))
    np.testing.assert_array_equal(np.stack(sync_env.actions), np.stack(async_env.actions))
    assert ControlConfig(mode="rtc", latency_ms=178).delay(20) == 4  # 3.56 steps at 20 Hz
    assert ControlConfig(mode="rtc", latency_ms=150).delay(20) == 3
    assert ControlConfig(mode="rtc", latency_ms=150, control_hz=50).delay(20) == 8
    assert ControlConfig(mode="sync", latency_ms=178).delay(20) == 0


def test_control_rtc_requests_carry_the_running_plan_with_the_delay_frozen():
    _, requests, _ = run(ControlConfig(mode="rtc", delay_steps=3, max_guidance=2.5))
    assert requests[0].prefix is None  # nothing runs before the first chunk
    for request in requests[1:]:
        t = int(request.state[0])
        prefix = request.prefix
        assert prefix.frozen_steps == 3 and prefix.max_guidance == 2.5
        assert prefix.actions_PA.shape == (16 - 4, 3)  # the plan's rows from the request's step on
        assert prefix.actions_PA[:, 0].tolist() == list(range(t, t + 12))


def test_control_configuration_errors_name_the_field():
    with pytest.raises(ValueError, match="control.mode 'fast': expected one of"):
        ControlConfig(mode="fast")
    with pytest.raises(ValueError, match="delay_steps or latency_ms, not both"):
        ControlConfig(mode="async", delay_steps=2, latency_ms=100)
    with pytest.raises(ValueError, match=r"unknown control settings \['delay'\]"):
        ControlConfig.from_dict({"mode": "async", "delay": 2})
    with pytest.raises(ValueError, match=r"unknown control.one_euro settings \['cutoff'\]"):
        ControlConfig.from_dict({"one_euro": {"cutoff": 1.0}})
    config = ControlConfig.from_dict({"mode": "rtc", "delay_steps": 4, "one_euro": {"min_cutoff": 2.0}})
    assert ControlConfig.from_dict(config.to_dict()) == config and config.one_euro.min_cutoff == 2.0


def test_control_jerk_is_the_mean_absolute_second_difference():
    actions = np.array([[0.0, 1.0], [1.0, 1.0], [4.0, 1.0], [9.0, 1.0]])
    assert action_jerk(actions) == pytest.approx(np.mean([2.0, 0.0, 2.0, 0.0]))
    assert action_jerk(actions[:2]) is None
    executor = ChunkExecutor(ControlConfig(mode="async", delay_steps=2), exec_steps=4, control_hz=20)
    executor.sent(0)
    with pytest.raises(ValueError, match="a chunk of 5 actions cannot run 4 steps after a delay of 2"):
        executor.receive(np.zeros((5, 2)), 0)


class SlowPolicy:
    """openpi-style client whose answers take a random few control periods; row i is for step t + i."""

    def __init__(self, robot: dict, period_s: float, chunk: int = 24, seed: int = 0) -> None:
        self.robot, self.period_s, self.chunk = robot, period_s, chunk
        self.rng = np.random.default_rng(seed)
        self.prefixes: list[tuple[int, dict]] = []
        self.lock = threading.Lock()

    def infer(self, obs: dict) -> dict:
        t = obs["step"]
        if PREFIX_KEY in obs:
            self.prefixes.append((t, obs[PREFIX_KEY]))
        time.sleep(self.period_s * self.rng.uniform(0.5, 7.0))
        return {"actions": np.stack([np.arange(t, t + self.chunk), np.full(self.chunk, t)], axis=1)}


@pytest.mark.parametrize("mode", ["sync", "async", "async_te", "rtc"])
def test_control_robot_loop_with_a_slow_policy_never_runs_a_stale_or_future_action(mode):
    robot: dict = {"sent": []}
    period = 0.004
    policy = SlowPolicy(robot, period)
    loop = RobotLoop(policy, ControlConfig(mode=mode, delay_steps=3), exec_steps=4, control_hz=1 / period,
                     observe=lambda: PolicyRequest({"cam": np.zeros((2, 2, 3), np.uint8)}, np.zeros(2), "move"),
                     send=robot["sent"].append)
    stats = loop.run(60)
    sent = np.stack(robot["sent"])
    np.testing.assert_allclose(sent[:, 0], np.arange(60), rtol=1e-12)  # each step's own action, whatever the latency
    assert np.all(np.diff(sent[:, 1]) >= 0)  # plans only ever move forward
    assert stats.steps == 60 and stats.requests - len(stats.delays) in (0, 1)  # at most the last still in flight
    if mode == "sync":
        assert stats.delays and set(stats.delays) == {0}
    else:
        assert all(d >= 3 for d in stats.delays[1:])  # never before the configured delay
    assert (mode == "rtc") == bool(policy.prefixes)
    for t, prefix in policy.prefixes:  # rtc: the running plan from the request's step on, its delay frozen
        rows = prefix["actions"][:, 0].tolist()
        assert prefix["frozen_steps"] == 3 and len(rows) >= 3 and rows == list(range(t, t + len(rows)))


def test_control_layer_imports_no_torch_for_simulator_workers():
    import subprocess
    import sys

    code = "import sys, vjepa_wam.control, vjepa_wam.serve.robot, vjepa_wam.sim.worker; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout == "False\n"
