"""Evaluating a served export: the same chunks and the same rollouts as the policy in-process."""

from __future__ import annotations

import numpy as np
import pytest

from tests.serve.test_policy import requests
from vjepa_wam.control import ControlConfig
from vjepa_wam.policy import WAMPolicy
from vjepa_wam.serve.client import RemotePolicy
from vjepa_wam.policy.export import export
from vjepa_wam.sim import list_episodes, run_evaluation
from vjepa_wam.sim.evaluate import load_policy

pytestmark = pytest.mark.integration


def test_served_export_equals_in_process_policy(demo_layout_checkpoint, tmp_path, serving):
    folder = export(demo_layout_checkpoint, tmp_path / "exported")
    with serving(["--model", str(folder)]) as (port, log):
        url = f"ws://127.0.0.1:{port}"
        local, remote = WAMPolicy.from_pretrained(folder), load_policy(url, {"noise_seed": 0})
        assert isinstance(remote, RemotePolicy) and remote.metadata["views"] == ["agentview"]
        for seed in (0, 1):  # two rounds: each episode's noise advances alike on both sides
            batch = [r for r in requests(3, seed=seed)]
            for r in batch:
                r.frames = {"agentview": r.frames["agentview"]}
            np.testing.assert_allclose(np.stack(remote.act(batch)), np.stack(local.act(batch)), atol=1e-5, rtol=1e-5)
        remote.close()

        episodes = list_episodes("demo", None, 1)
        env = {"max_steps": 6, "exec_steps": 4}
        runs = {}
        for name, policy in (("local", WAMPolicy.from_pretrained(folder)), ("remote", RemotePolicy(url))):
            runs[name] = run_evaluation("demo", env, episodes, policy, num_workers=2,
                                        out_jsonl=tmp_path / name / "episodes.jsonl", video_episodes=2,
                                        timeout_s=300, control=ControlConfig(mode="sync_te", ensemble_decay=0.1))
    local_run, remote_run = runs["local"], runs["remote"]
    strip = lambda records: [{k: r[k] for k in ("episode_id", "success", "steps")} for r in records]  # noqa: E731
    assert strip(local_run.records) == strip(remote_run.records) and len(local_run.records) == 2
    assert set(local_run.videos) == set(remote_run.videos) == {e.episode_id for e in episodes}
    for episode_id, frames in local_run.videos.items():  # the same actions: the same rendered trajectories
        np.testing.assert_array_equal(frames, remote_run.videos[episode_id])
    assert "bad observation" not in log.read_text()
