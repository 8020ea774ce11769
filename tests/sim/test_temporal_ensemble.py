"""TemporalEnsemble: ACT-style blending of the overlapping chunks of one episode's requests."""

from __future__ import annotations

import numpy as np
import pytest

from vjepa_wam.callbacks.rollout_eval import RolloutEvaluation
from vjepa_wam.policy import TemporalEnsemble
from vjepa_wam.sim.base import PolicyRequest


class Scripted:
    """Returns queued (K, A) chunks, one per request."""

    def __init__(self, chunks):
        self.chunks = list(chunks)

    def act(self, requests):
        return [self.chunks.pop(0) for _ in requests]


def request(episode: str) -> PolicyRequest:
    return PolicyRequest({"agentview": np.zeros((2, 4, 4, 3), np.uint8)}, np.zeros(8, np.float32), "x", episode)


def test_blends_every_stored_prediction_of_the_steps_about_to_run():
    k, a = 6, 2
    first = np.full((k, a), 1.0)
    second = np.full((k, a), 3.0)
    third = np.full((k, a), 7.0)
    policy = TemporalEnsemble(Scripted([first, second, third]), exec_steps=2, decay=0.5)
    np.testing.assert_allclose(policy.act([request("e")])[0], first)  # nothing older: the chunk itself
    out = policy.act([request("e")])[0]
    w = np.exp(-0.5 * np.arange(2))  # oldest first: first's steps 2-3, then second's steps 0-1
    np.testing.assert_allclose(out[:2], np.full((2, a), (w @ [1.0, 3.0]) / w.sum()))
    np.testing.assert_allclose(out[2:], second[2:])  # rows past exec_steps: the newest plan
    out = policy.act([request("e")])[0]  # first's steps 4-5, second's 2-3, third's 0-1
    w = np.exp(-0.5 * np.arange(3))
    np.testing.assert_allclose(out[:2], np.full((2, a), (w @ [1.0, 3.0, 7.0]) / w.sum()))


def test_episodes_keep_separate_histories_and_old_chunks_expire():
    chunks = [np.full((4, 1), float(v)) for v in (1, 10, 2, 4)]
    policy = TemporalEnsemble(Scripted(chunks), exec_steps=2, decay=0.0)
    a, b = policy.act([request("a"), request("b")])
    np.testing.assert_allclose(a, 1.0)
    np.testing.assert_allclose(b, 10.0)
    (a,) = policy.act([request("a")])
    np.testing.assert_allclose(a[:2], 1.5)  # mean of episode a's two plans, never b's
    (a,) = policy.act([request("a")])
    np.testing.assert_allclose(a[:2], 3.0)  # the first chunk (4 steps) no longer covers steps 4-5


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="exec_steps must be >= 1"):
        TemporalEnsemble(Scripted([]), exec_steps=0)
    with pytest.raises(ValueError, match="a chunk of 2 actions for exec_steps 4"):
        TemporalEnsemble(Scripted([np.zeros((2, 7))]), exec_steps=4).act([request("e")])


class _Module:
    def rollout_policy(self, noise_seed=0):
        return Scripted([])


def test_the_callback_takes_exec_steps_from_the_simulators_spec(tmp_path):
    callback = RolloutEvaluation(suite="demo", env_kwargs={"max_steps": 12}, temporal_ensemble=0.1)
    policy = callback.policy(_Module(), out_dir=tmp_path)  # no env_kwargs.exec_steps: the demo env's default
    assert isinstance(policy, TemporalEnsemble) and policy.exec_steps == 8 and policy.decay == 0.1
    assert callback.env_spec().exec_steps == 8 and callback.env_spec().max_steps == 12  # asked once, then kept
    assert (tmp_path / "workers" / "spec.log").is_file()


@pytest.mark.integration
def test_temporal_ensembling_runs_libero_rollouts(tmp_path):
    from vjepa_wam.sim import list_episodes, run_evaluation

    from .fake_envs import ConstantPolicy

    callback = RolloutEvaluation(suite="libero_spatial", env_kwargs={"max_steps": 20}, tasks=["0"], episodes_per_task=1,
                                 temporal_ensemble=0.1)

    class Module:
        def rollout_policy(self, noise_seed=0):
            return ConstantPolicy(steps=32, action_dim=7, value=0.0)

    episodes = list_episodes("libero_spatial", ["0"], 1)
    policy = callback.policy(Module(), episodes[0], tmp_path)
    assert policy.exec_steps == 16  # LIBERO's protocol: 16 of each 32-step chunk, from the env's spec
    summary = run_evaluation("libero_spatial", {"max_steps": 20}, episodes, policy, out_jsonl=tmp_path / "r.jsonl")
    (record,) = summary.records
    assert not record["lost"] and record["steps"] == 20 and record["failure_reason"] == "max_steps"
