"""experiments.demo_gen writes the original LIBERO HDF5 layout, one file per instruction."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from experiments.demo_gen import generate_demos, main
from vjepa_wam.sim.demo import task_layout

pytestmark = pytest.mark.integration  # scripted demonstrations in simulator worker processes


def test_demos_in_libero_hdf5_layout(tmp_path):
    summary = generate_demos(tmp_path, episodes=4, seed=0, workers=1)
    assert summary["attempted"] == 4 and summary["expert_success_rate"] >= 0.75
    assert sorted(p.name for p in tmp_path.glob("*.hdf5")) == ["reach_the_green_cube_demo.hdf5",
                                                                "reach_the_red_cube_demo.hdf5"]
    with h5py.File(tmp_path / "reach_the_red_cube_demo.hdf5") as handle:
        data = handle["data"]
        assert json.loads(data.attrs["problem_info"])["language_instruction"] == "reach the red cube"
        assert data.attrs["num_demos"] == summary["per_instruction"]["reach the red cube"]["succeeded"]
        demo = data["demo_0"]
        steps = demo["actions"].shape[0]
        assert demo["actions"].shape == (steps, 7) and demo.attrs["num_samples"] == steps
        assert demo["obs/agentview_rgb"].shape == (steps, 64, 64, 3) and demo["obs/agentview_rgb"].dtype == np.uint8
        assert demo["obs/ee_states"].shape == (steps, 6) and demo["obs/gripper_states"].shape == (steps, 2)
        assert demo["obs/joint_states"].shape == (steps, 7) and "eye_in_hand_rgb" not in demo["obs"]
        assert demo.attrs["seed"] % 2 == 0  # red targets come from even seeds
        assert np.all(demo["actions"][:, 6] == 1.0)  # the gripper stays closed
        # the state of step t + 1 moved along the action of step t (observation precedes action)
        moved = demo["obs/ee_states"][1:, :3] - demo["obs/ee_states"][:-1, :3]
        assert (np.sign(moved[:3, :2]) == np.sign(demo["actions"][:3, :2])).mean() > 0.8
    written = json.loads((tmp_path / "demo_gen.json").read_text())
    assert written["attempted"] == 4 and written["task"] == task_layout() and written["env_args"]["expert_noise"] == 0
    assert not list(tmp_path.glob("*.tmp*"))


def test_cli_with_the_wrist_view(tmp_path):
    summary = main(["--out", str(tmp_path), "--episodes", "2", "--workers", "1", "--cameras", "agentview",
                    "wrist", "--image-size", "32"])
    assert summary["attempted"] == 2
    with h5py.File(tmp_path / "reach_the_green_cube_demo.hdf5") as handle:
        obs = handle["data/demo_0/obs"]
        assert obs["eye_in_hand_rgb"].shape[1:] == (32, 32, 3) and obs["agentview_rgb"].shape[1:] == (32, 32, 3)


class _Recorder:
    """Wraps a DemoEnv and keeps the actions it was stepped with."""

    def __init__(self, env):
        self.env, self.executed = env, []

    def __getattr__(self, name):
        return getattr(self.env, name)

    def step(self, action, render=True):
        self.executed.append(np.asarray(action).copy())
        return self.env.step(action, render=render)


def test_noise_perturbs_execution_but_labels_stay_the_experts():
    from experiments.demo_gen import _worker_env, record_demo

    env = _worker_env(("agentview",), 16, 80, False)  # this process's cached simulator (one GL context)
    clean = record_demo(env, seed=2)
    noisy_env = _Recorder(env)
    noisy = record_demo(noisy_env, seed=2, noise=0.3)
    executed = np.stack(noisy_env.executed)
    assert clean["success"] and noisy["success"]
    assert np.abs(executed[:, :3] - noisy["actions"][:, :3]).max() > 0.05  # the executed actions were perturbed
    assert np.abs(noisy["actions"]).max() <= 1.0 and np.all(executed[:, 6] == noisy["actions"][:, 6])
    steps = min(len(clean["actions"]), len(noisy["actions"]))
    assert not np.allclose(clean["ee_states"][:steps], noisy["ee_states"][:steps])  # other states visited
    # the label at each visited state is the clean expert's: replaying the executed actions reproduces them
    env.reset(seed=2, render=False)
    relabel = []
    for action in executed:
        relabel.append(env.expert_action())
        env.step(action, render=False)
    np.testing.assert_allclose(np.stack(relabel), noisy["actions"], atol=1e-9)
