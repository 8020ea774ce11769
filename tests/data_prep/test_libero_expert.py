"""Expert demonstrations in LIBERO's original HDF5 layout: written as create_dataset.py writes them, converted by the
command that converts LIBERO's own files, checked against what was recorded; the expert in the real simulator."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from data_prep.cli import main
from data_prep.libero_expert import CAP_INDEX, write_libero_file
from vjepa_wam.data.shards import iter_episodes

TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
PROMPT = "pick up the alphabet soup and place it in the basket"  # the benchmark's task.language


def _recorded(steps: int, seed: int, size: int = 8) -> dict:
    """A played-back demonstration as play_back returns it, exact by construction: ``states[t]`` before action t
    (arm joints at qpos[0:7], after the time entry), every ``obs`` after it (the next state's joints)."""
    rng = np.random.default_rng(seed)
    joints = rng.uniform(-1, 1, (steps + 1, 7))
    states = np.concatenate([np.arange(steps)[:, None] * 0.05, joints[:-1], rng.normal(size=(steps, 20))], 1)
    images = rng.integers(0, 256, (steps, size, size, 3), dtype=np.uint8)
    ee = rng.normal(size=(steps, 6))
    return {"seed": seed, "states": states, "actions": rng.uniform(-1, 1, (steps, 7)),
            "agentview_rgb": images, "eye_in_hand_rgb": images[:, ::-1].copy(), "joint_states": joints[1:],
            "gripper_states": rng.normal(size=(steps, 2)), "ee_states": ee, "robot_states": rng.normal(size=(steps, 9))}


def _attrs(bddl_path: Path) -> dict[str, str]:
    problem = {"problem_name": "libero_floor_manipulation", "domain_name": "robosuite",
               "language_instruction": "Pick the alphabet soup and place it in the basket"}
    return {"env_name": "LiberoFloorManipulation", "problem_info": json.dumps(problem),
            "macros_image_convention": "opengl", "bddl_file_name": str(bddl_path),
            "bddl_file_content": "(define (problem LIBERO_Floor_Manipulation))", "env_args": json.dumps({"type": 1})}


def test_the_layout_is_create_dataset_s_and_converts_to_what_was_recorded(tmp_path):
    demos = [_recorded(12, 0), _recorded(9, 1)]
    demos[1]["executed_actions"] = demos[1]["actions"] + 0.1  # DART labels: the executed commands beside them
    src = tmp_path / "raw"
    src.mkdir()
    path = src / f"{TASK}_demo.hdf5"
    write_libero_file(path, _attrs(Path("/libero/bddl_files/libero_object") / f"{TASK}.bddl"), demos)
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert {"env_name", "problem_info", "macros_image_convention", "bddl_file_name", "bddl_file_content",
                "env_args", "num_demos", "total"} <= set(data.attrs)
        assert (data.attrs["num_demos"], data.attrs["total"]) == (2, 21)
        assert set(data["demo_0"]) == {"actions", "states", "robot_states", "rewards", "dones", "obs"}
        assert set(data["demo_1"]) == set(data["demo_0"]) | {"executed_actions"}
        np.testing.assert_array_equal(data["demo_1/executed_actions"][()], demos[1]["executed_actions"])
        assert set(data["demo_0/obs"]) == {"agentview_rgb", "eye_in_hand_rgb", "gripper_states", "joint_states",
                                           "ee_states", "ee_pos", "ee_ori"}
        assert data["demo_1/dones"][()].tolist() == [0] * 8 + [1] and data["demo_1"].attrs["num_samples"] == 9
        np.testing.assert_array_equal(data["demo_0/obs/ee_pos"][()], demos[0]["ee_states"][:, :3])
    out = tmp_path / "data"
    assert main(["libero-hdf5", "--src", str(src), "--out", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    facts = manifest["source"]["frame_alignment"]["files"][path.name]
    assert facts["stored"] == "observation_after_action"
    episodes = sorted(iter_episodes(out), key=lambda e: e.source["demo"])
    assert [e.source["demo"] for e in episodes] == ["demo_0", "demo_1"]
    for episode, demo in zip(episodes, demos):
        # observation t - 1 (stored after action t - 1) is the one action t was chosen from; rotated upright
        np.testing.assert_array_equal(episode.frames["agentview"], demo["agentview_rgb"][:-1, ::-1, ::-1])
        np.testing.assert_array_equal(episode.frames["wrist"], demo["eye_in_hand_rgb"][:-1, ::-1, ::-1])
        np.testing.assert_allclose(episode.actions, demo["actions"][1:], rtol=0, atol=1e-6)  # float32 shards
        expected = np.concatenate([demo["ee_states"], demo["gripper_states"]], 1)[:-1]
        np.testing.assert_allclose(episode.state, expected, rtol=0, atol=1e-6)
        assert episode.instructions == [PROMPT]
        assert episode.source["bddl_instruction"] == "Pick the alphabet soup and place it in the basket"
        assert episode.source["suite"] == "libero_object" and episode.source["task"] == TASK


def test_an_empty_demo_list_still_writes_a_readable_file(tmp_path):
    path = tmp_path / f"{TASK}_demo.hdf5"
    write_libero_file(path, _attrs(Path(f"{TASK}.bddl")), [])
    with h5py.File(path, "r") as f:
        assert (f["data"].attrs["num_demos"], len(f["data"])) == (0, 0)


@pytest.mark.integration
def test_the_expert_succeeds_in_the_real_simulator_and_play_back_reproduces_it():
    from data_prep.libero_expert import PickPlaceExpert, play_back, run_expert
    from vjepa_wam.sim.libero import LiberoEnv

    env = LiberoEnv("libero_object", 0, image_size=16)
    try:
        expert = PickPlaceExpert(env)
        assert (expert.object, expert.container) == ("alphabet_soup_1", "basket_1")
        raw = run_expert(env, init_state=0)
        assert raw["success"], "the expert fails on init state 0 of libero_object task 0"
        assert raw["states"].shape[0] == raw["steps"] + 1 and raw["actions"].shape == (raw["steps"], 7)
        demo = play_back(env, raw["states"], raw["actions"])
    finally:
        env.close()
    assert demo["success"]
    assert len(demo["actions"]) == raw["steps"] - CAP_INDEX
    np.testing.assert_array_equal(demo["actions"], raw["actions"][CAP_INDEX:])
    # played back from the first state: the controller's internal goal is no part of the MuJoCo state, so the
    # play-back drifts a little from the raw run (arm joints: measured 0.0028 in norm after 5 steps); LIBERO's
    # create_dataset.py warns above a state difference of norm 0.01, the bound used here on the arm joints
    assert np.linalg.norm(demo["states"][0][1:8] - raw["states"][CAP_INDEX][1:8]) < 0.01
    assert demo["agentview_rgb"].shape == (len(demo["actions"]), 16, 16, 3)


@pytest.mark.integration
def test_the_noisy_expert_is_seeded_corrects_itself_and_keeps_one_hand_turn_per_task():
    from data_prep.libero_expert import NOISY_WAYPOINTS, PickPlaceExpert, draw_scene, run_expert
    from vjepa_wam.sim.libero import LiberoEnv

    env = LiberoEnv("libero_object", 0, image_size=16)
    env._env.env.hard_reset = False
    try:
        noisy = run_expert(env, seed=1000, noise=0.3, yaw="nominal")
        again = run_expert(env, seed=1000, noise=0.3, yaw="nominal", labels="expert")
        clean = run_expert(env, seed=1000, noise=0.0, yaw="nominal")
        # the scene seed draws the noise: the same seed, the same run, up to the physics of a reset without a model
        # rebuild (measured: 0.0062 at most over the 110 steps); another draw differs by about 0.4 (std 0.3 x 2**0.5)
        assert noisy["actions"].shape == again["actions"].shape
        np.testing.assert_allclose(noisy["actions"], again["actions"], atol=0.05)
        assert noisy["success"] and clean["success"], "the expert fails scene 1000 of libero_object task 0"
        assert not np.array_equal(noisy["actions"][:20, :3], clean["actions"][:20, :3])
        # stored actions: the executed ones by default; DART's labels are the commands before the noise, which
        # differ on the steps that move (by the noise drawn there) and equal the executed ones elsewhere
        np.testing.assert_array_equal(noisy["labels"], noisy["actions"])
        np.testing.assert_array_equal(clean["labels"], clean["actions"])
        moved = np.abs(again["labels"][:, :3] - again["actions"][:, :3]).max(1) > 0
        assert 0.5 < moved.mean() < 1.0 and np.abs(again["labels"][:, :3]).max() <= 1.0
        np.testing.assert_array_equal(again["labels"][:, 3:], again["actions"][:, 3:])
        # correlated noise: the executed-minus-commanded translation follows u_t = rho u_(t-1) + ..., so its lag-1
        # autocorrelation is about rho (0.9), where white noise's is about 0
        pushed = run_expert(env, seed=1000, noise=0.3, yaw="nominal", labels="expert", correlation=0.9)
        lag1 = []
        for run in (again, pushed):
            d = run["actions"][:, :3] - run["labels"][:, :3]
            d = d[np.abs(d).max(1) > 0]  # the moving steps (the noise is off while the gripper closes or opens)
            lag1.append(np.mean([np.corrcoef(d[:-1, i], d[1:, i])[0, 1] for i in range(3)]))
        assert abs(lag1[0]) < 0.3 and lag1[1] > 0.6, lag1
        # the gripper closes on the same commands: the noise is on the translation only
        assert set(np.unique(noisy["actions"][:, 6])) <= {-1.0, 1.0}
        # "nominal": the turn is chosen before the scene is drawn, so two scenes get the same one
        turns = []
        for seed in (1000, 1003):
            env.reset(seed=seed, render=False)
            expert = PickPlaceExpert(env)
            expert.fix_yaw()
            before = expert._target_rot.copy()
            draw_scene(env, np.random.default_rng(seed))
            turns.append(before)
        np.testing.assert_allclose(turns[0], turns[1], atol=1e-6)
    finally:
        env.close()
    assert set(NOISY_WAYPOINTS) <= {w.name for w in PickPlaceExpert.PLAN}
    with pytest.raises(ValueError, match="noise"):
        run_expert(None, seed=0, noise=-1.0)


def test_a_folder_of_attempts_refuses_another_expert_s_settings(tmp_path):
    from data_prep.libero_expert import generate

    parts = tmp_path / ".parts" / "some_task"
    parts.mkdir(parents=True)
    (parts / "scene_1000.npz").write_bytes(b"")  # an attempt of the expert before settings were recorded
    made = "--noise 0.0 --yaw scene --scenes drawn --labels executed --correlation 0.0"
    asked = "--noise 0.3 --yaw nominal --scenes drawn --labels executed --correlation 0.0"
    with pytest.raises(ValueError, match=f"{made}, not {asked}"):
        generate(tmp_path, "libero_object", [0], 1, noise=0.3, yaw="nominal")
    with pytest.raises(ValueError, match="yaw"):
        generate(tmp_path, "libero_object", [0], 1, yaw="sideways")
    with pytest.raises(ValueError, match="labels"):
        generate(tmp_path, "libero_object", [0], 1, labels="noisy")
