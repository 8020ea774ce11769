"""``make libero-cpu`` in miniature: 1 task, 2 expert demonstrations, 4 training steps, 1 episode of 24 steps, in
process and served."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from vjepa_wam.data.shards import iter_episodes
from vjepa_wam.sim.results import read_results

TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"


@pytest.mark.integration
def test_the_whole_pipeline_runs_and_its_data_is_what_the_expert_recorded(tmp_path, monkeypatch):
    from experiments.libero_cpu import main

    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    out, results = tmp_path / "run", tmp_path / "libero_cpu.json"
    args = ["--out", str(out), "--tasks", "0", "--demos", "2", "--max-steps", "4", "--episodes", "1",
            "--eval-max-steps", "24", "--results", str(results)]
    main(args)
    result = json.loads(results.read_text())
    (row,) = result["tasks"]
    assert (row["task"], row["language"], row["demos"]) == (TASK, "pick up the alphabet soup and place it in the "
                                                            "basket", 2)
    assert 0 < row["expert_success"] <= 1 and row["episodes"] == 1 and row["success"] in (0.0, 1.0)
    assert result["protocol"]["seed"] == 7 and result["protocol"]["settle_steps"] == 10
    # the pipeline replans every 4 steps, in process and served, and names it as a deviation from the protocol's 16
    assert result["protocol"]["exec_steps"] == 4 and "exec_steps" in result["protocol"]["deviations"]
    assert {"expert", "convert", "policy", "served"} <= set(result["stage_seconds"])
    # the served evaluation: the same episodes, records of the same fields, its outcome compared per init state
    (in_process,) = [read_results(p) for p in (out / "policy" / "runs").glob("*/version_*/rollouts/*/episodes.jsonl")]
    served = read_results(out / "served" / "task00.jsonl")
    assert [r["episode_id"] for r in served] == [r["episode_id"] for r in in_process] == ["libero_object/00/000"]
    assert set(served[0]) == set(in_process[0]) and served[0]["init_state"] == 0 and not served[0]["lost"]
    assert served[0]["instruction"] == in_process[0]["instruction"] == row["language"]
    assert served[0]["steps"] == 24 or served[0]["success"]
    assert row["served_episodes"] == 1 and row["served_success"] == float(served[0]["success"])
    assert row["served_differs"] == ([] if served[0]["success"] == in_process[0]["success"] else [0])
    # the same noise per episode: the executed actions' jerk agrees to 5e-7 (relative), where a server of another
    # --noise-seed gives 0.475 instead of 0.536, 11% off (both measured 2026-12-24; docs/libero_cpu.md)
    assert served[0]["jerk"] == pytest.approx(in_process[0]["jerk"], rel=1e-3)
    assert "connection from" in (out / "served" / "server.log").read_text()
    # the converted episodes hold exactly what the expert recorded (observation t - 1 with action t, upright)
    with h5py.File(out / "raw" / f"{TASK}_demo.hdf5", "r") as f:
        stored = {d: {k: f["data"][d]["obs"][k][()] for k in ("agentview_rgb", "ee_states", "gripper_states")}
                  | {"actions": f["data"][d]["actions"][()], "seed": int(f["data"][d].attrs["seed"])}
                  for d in f["data"]}
    parts = {int(p.stem.split("_")[1]): p for p in (out / "raw" / ".parts" / TASK).glob("scene_*.npz")}
    episodes = {e.source["demo"]: e for e in iter_episodes(out / "data")}
    assert sorted(episodes) == sorted(stored) == ["demo_0", "demo_1"]
    for demo, episode in episodes.items():
        with np.load(parts[stored[demo]["seed"]]) as recorded:
            np.testing.assert_array_equal(stored[demo]["agentview_rgb"], recorded["agentview_rgb"])
            np.testing.assert_array_equal(episode.frames["agentview"], recorded["agentview_rgb"][:-1, ::-1, ::-1])
            np.testing.assert_allclose(episode.actions, recorded["actions"][1:], rtol=0, atol=1e-6)
            # DART's labels: the stored actions are the expert's commands, the executed (noisy) ones are kept beside
            assert not np.array_equal(recorded["executed_actions"], recorded["actions"])
            np.testing.assert_array_equal(recorded["executed_actions"][:, 3:], recorded["actions"][:, 3:])
        assert episode.instructions == [row["language"]]
    # what the rollouts show the policy in a recorded state is what training read for it: frame j of a converted
    # episode is the observation of the state before its action j (the file's states[j + 1]: the file's first step
    # is dropped). Measured on the 64 px demonstrations of the full run: mean |difference| 0.4-0.6 grey levels
    # (agentview), 0.6-2.4 (wrist), state within 1e-3 (a set state against a stepped one); one step off gives
    # 2.0-2.5, 6-14 and 0.012, an unrotated image about 53.
    from vjepa_wam.sim.libero import LiberoEnv

    env = LiberoEnv("libero_object", 0, image_size=64)
    try:
        env.reset()
        with h5py.File(out / "raw" / f"{TASK}_demo.hdf5", "r") as f:
            states = f["data"]["demo_0"]["states"][()]
        episode = episodes["demo_0"]
        for j in (0, len(episode.actions) // 2, len(episode.actions) - 1):
            seen = env.observe_state(states[j + 1])
            assert np.abs(seen.images["agentview"].astype(int) - episode.frames["agentview"][j]).mean() < 1.2, j
            assert np.abs(seen.images["wrist"].astype(int) - episode.frames["wrist"][j]).mean() < 4.0, j
            np.testing.assert_allclose(seen.state, episode.state[j], rtol=0, atol=4e-3)
    finally:
        env.close()
    # the release probe on the miniature checkpoint: every 3rd frame of both demonstrations, the release window
    # found in each (every stored demonstration succeeded, so its gripper opens)
    from experiments.libero_probe import main as probe_main

    (ckpt,) = (out / "policy" / "runs").glob("*/version_*/checkpoints/last.ckpt")
    report = probe_main(["--root", str(out / "data"), "--ckpt", str(ckpt), "--out", str(tmp_path / "probe.json")])
    assert report["demonstrations"] == {row["language"]: 2}
    assert report["all"]["frames"] == sum(len(range(4, len(e.actions) - 4, 3)) for e in episodes.values())
    assert 0 < report["release"]["frames"] <= 2 * 3 and 0 <= report["release"]["gripper"] <= 2
    assert json.loads((tmp_path / "probe.json").read_text()) == report
    # resumable: a second run finds every stage's output and redoes nothing
    hdf5 = (out / "raw" / f"{TASK}_demo.hdf5").stat().st_mtime_ns
    served_bytes = (out / "served" / "task00.jsonl").read_bytes()
    versions = sorted((out / "policy" / "runs").glob("*/version_*"))  # one of fit, one of validate
    main(args)
    assert (out / "raw" / f"{TASK}_demo.hdf5").stat().st_mtime_ns == hdf5
    assert sorted((out / "policy" / "runs").glob("*/version_*")) == versions  # neither fit nor validate ran again
    assert (out / "served" / "task00.jsonl").read_bytes() == served_bytes  # no episode served again
