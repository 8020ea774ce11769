"""LIBERO HDF5 conversion: content, manifest, validation errors, resumable byte-identical shards."""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest

import data_prep.shards as prep_shards
from data_prep.cli import main
from data_prep.libero_hdf5 import PAPER_SET, LiberoHDF5Source, paper_set_note
from data_prep.shards import EpisodeError, write_dataset
from data_prep.testing import write_libero_hdf5
from vjepa_wam.data.shards import iter_episodes, sha256_file


def test_converts_state_actions_frames_and_instruction(libero_src, tmp_path):
    out = tmp_path / "out"
    assert main(["libero-hdf5", "--src", str(libero_src), "--out", str(out), "--shard-size", "3"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["episodes"] == 4 and manifest["frames"] == 2 * 12 + 2 * 10
    assert manifest["views"] == ["agentview", "wrist"]
    assert [s["episodes"] for s in manifest["shards"]] == [3, 1]
    assert manifest["keys"]["state"]["shape"] == [None, 8] and manifest["keys"]["actions"]["shape"] == [None, 7]
    assert manifest["keys"]["frames"]["agentview"] == {"shape": [None, 16, 16, 3], "dtype": "uint8", "codec": "npy"}
    assert "rotated by 180 degrees" in manifest["source"]["image_orientation"]
    src_file = libero_src / "libero_goal" / "open_the_drawer_demo.hdf5"
    assert manifest["source_files"]["libero_goal/open_the_drawer_demo.hdf5"] == sha256_file(src_file)
    for shard in manifest["shards"]:
        assert sha256_file(out / shard["path"]) == shard["sha256"]

    episodes = {e.episode_id: e for e in iter_episodes(out)}
    ep = episodes["libero_goal__open_the_drawer_demo__demo_1"]
    with h5py.File(src_file) as f:
        demo = f["data/demo_1"]
        expected_state = np.concatenate([demo["obs/ee_states"][()][:, :6], demo["obs/gripper_states"][()]], 1)
        np.testing.assert_allclose(ep.state, expected_state, rtol=1e-6)
        np.testing.assert_allclose(ep.actions, demo["actions"][()], rtol=1e-6)
        # upside-down LIBERO frames are stored rotated by 180 degrees, as the rollout adapter shows them
        np.testing.assert_array_equal(ep.frames["agentview"], demo["obs/agentview_rgb"][()][:, ::-1, ::-1])
        np.testing.assert_array_equal(ep.frames["wrist"], demo["obs/eye_in_hand_rgb"][()][:, ::-1, ::-1])
    assert ep.instructions == ["open the middle drawer"] and ep.fps == 20.0
    assert manifest["instructions"] == ["open the middle drawer", "push the plate to the front"]


def _corrupt(path, demo, key, value=None, delete=False):
    with h5py.File(path, "r+") as f:
        group = f[f"data/{demo}"]
        if delete:
            del group[key]
        else:
            del group[key]
            group[key] = value


@pytest.mark.parametrize(
    "key, make, expected",
    [
        ("actions", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 5, np.nan, a), "non-finite"),
        ("obs/gripper_states", None, "missing"),
        ("obs/agentview_rgb", lambda a: a.astype(np.float32), "dtype float32"),
        ("obs/eye_in_hand_rgb", lambda a: a[:, :, :, :2], "expected last dimension 3"),
        ("actions", lambda a: a[:5], "shape (5, 7)"),
    ],
)
def test_bad_input_names_file_episode_and_key(libero_src, tmp_path, key, make, expected):
    path = libero_src / "libero_goal" / "push_the_plate_demo.hdf5"
    with h5py.File(path) as f:
        value = None if make is None else make(f[f"data/demo_1/{key}"][()])
    _corrupt(path, "demo_1", key, value, delete=make is None)
    with pytest.raises(EpisodeError) as info:
        write_dataset(LiberoHDF5Source(libero_src), tmp_path / "out")
    msg = str(info.value)
    assert "push_the_plate_demo.hdf5" in msg and "demo_1" in msg and key.split("/")[-1] in msg and expected in msg


@pytest.mark.parametrize("alignment, row", [("observation_after_action", 7), ("observation_before_action", 7),
                                            ("observation_after_action", 1)])
def test_a_nan_is_reported_at_its_row_in_the_file_whatever_the_alignment_shift(libero_src, tmp_path, alignment, row):
    """The one-step shift of observation-after-action files drops action row 0: positions are still the file's."""
    path = libero_src / "libero_goal" / "push_the_plate_demo.hdf5"
    with h5py.File(path, "r+") as f:
        actions = f["data/demo_1/actions"][()]
        actions[row, 3] = np.nan
        f["data/demo_1/actions"][...] = actions
    with pytest.raises(EpisodeError, match=rf"key 'data/demo_1/actions': non-finite value nan at row {row}, dim 3"):
        write_dataset(LiberoHDF5Source(libero_src, frame_alignment=alignment), tmp_path / "out")


def test_empty_episode_and_skip_bad(libero_src, tmp_path, capsys):
    path = libero_src / "libero_goal" / "open_the_drawer_demo.hdf5"
    with h5py.File(path, "r+") as f:
        for name in ("ee_states", "gripper_states", "agentview_rgb", "eye_in_hand_rgb"):
            data = f[f"data/demo_0/obs/{name}"][()][:0]
            del f[f"data/demo_0/obs/{name}"]
            f[f"data/demo_0/obs/{name}"] = data
        data = f["data/demo_0/actions"][()][:0]
        del f["data/demo_0/actions"]
        f["data/demo_0/actions"] = data
    with pytest.raises(EpisodeError, match=r"open_the_drawer_demo.hdf5: episode \S*demo_0: .*empty episode"):
        write_dataset(LiberoHDF5Source(libero_src), tmp_path / "strict")
    out = tmp_path / "lenient"
    assert main(["libero-hdf5", "--src", str(libero_src), "--out", str(out), "--skip-bad"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["episodes"] == 3
    assert manifest["skipped"][0]["episode"].endswith("demo_0") and "empty" in manifest["skipped"][0]["problem"]
    assert "skipping bad episode" in capsys.readouterr().err
    assert main(["libero-hdf5", "--src", str(libero_src), "--out", str(tmp_path / "again")]) == 1
    assert "empty episode" in capsys.readouterr().err


def test_missing_instruction_attribute(libero_src, tmp_path):
    path = libero_src / "libero_goal" / "open_the_drawer_demo.hdf5"
    with h5py.File(path, "r+") as f:
        del f["data"].attrs["problem_info"]
    with pytest.raises(EpisodeError, match="problem_info"):
        write_dataset(LiberoHDF5Source(libero_src), tmp_path / "out")


def _tree_bytes(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_interrupted_conversion_resumes_byte_identical(libero_src, tmp_path, monkeypatch):
    clean = tmp_path / "clean"
    write_dataset(LiberoHDF5Source(libero_src), clean, shard_size=1)

    resumed = tmp_path / "resumed"
    real_write = prep_shards._write_shard
    calls = {"n": 0}

    def crash_after_first(source, refs, path, codec, skip_bad, bar):
        calls["n"] += 1
        if calls["n"] == 2:  # simulate a kill while the second shard is being written
            path.with_name(path.name + ".tmp").write_bytes(b"partial tar bytes")
            raise KeyboardInterrupt
        return real_write(source, refs, path, codec, skip_bad, bar)

    monkeypatch.setattr(prep_shards, "_write_shard", crash_after_first)
    with pytest.raises(KeyboardInterrupt):
        write_dataset(LiberoHDF5Source(libero_src), resumed, shard_size=1)
    assert (resumed / "shards" / "episodes-000000.tar").is_file()
    assert (resumed / "shards" / "episodes-000001.tar.tmp").is_file()
    assert not (resumed / "manifest.json").exists()

    monkeypatch.setattr(prep_shards, "_write_shard", real_write)
    first = (resumed / "shards" / "episodes-000000.tar").stat().st_mtime_ns
    write_dataset(LiberoHDF5Source(libero_src), resumed, shard_size=1)
    assert (resumed / "shards" / "episodes-000000.tar").stat().st_mtime_ns == first  # finished shard kept
    assert _tree_bytes(resumed) == _tree_bytes(clean)  # every shard, summary and the manifest


def test_mp4_frame_codec_round_trip(libero_src, tmp_path):
    out = tmp_path / "mp4"
    write_dataset(LiberoHDF5Source(libero_src), out, codec="mp4")
    again = tmp_path / "mp4_again"
    write_dataset(LiberoHDF5Source(libero_src), again, codec="mp4")
    assert _tree_bytes(out) == _tree_bytes(again)  # the encoder is deterministic
    ep = next(iter_episodes(out))
    with h5py.File(libero_src / "libero_goal" / "open_the_drawer_demo.hdf5") as f:
        reference = f["data/demo_0/obs/agentview_rgb"][()][:, ::-1, ::-1].astype(np.float32)  # stored rotated
    assert ep.frames["agentview"].shape == reference.shape
    assert np.abs(ep.frames["agentview"].astype(np.float32) - reference).mean() < 6.0


def test_shards_mix_tasks_in_a_recorded_seeded_order(libero_src, tmp_path):
    # the source lists its episodes task by task; shards of two must each hold both tasks
    source_ids = [f"libero_goal__{t}_demo__demo_{i}" for t in ("open_the_drawer", "push_the_plate") for i in (0, 1)]
    kept = write_dataset(LiberoHDF5Source(libero_src), tmp_path / "kept", shard_size=2, shuffle_seed=None)
    assert [i for s in kept["shards"] for i in s["episode_ids"]] == source_ids and kept["shuffle_seed"] is None
    mixed = write_dataset(LiberoHDF5Source(libero_src), tmp_path / "mixed", shard_size=2, shuffle_seed=0)
    order = [i for s in mixed["shards"] for i in s["episode_ids"]]
    assert sorted(order) == source_ids and order == [source_ids[i] for i in prep_shards.episode_order(4, 0)]
    assert all(len({i.split("__")[1] for i in s["episode_ids"]}) == 2 for s in mixed["shards"])
    plan = json.loads((tmp_path / "mixed" / "shards" / "order.json").read_text())
    assert plan == prep_shards.conversion_plan(LiberoHDF5Source(libero_src).refs(), 0, 2, "npy")
    assert plan["shuffle_seed"] == 0 and plan["episodes"] == 4
    cli = tmp_path / "cli"
    argv = ["libero-hdf5", "--src", str(libero_src), "--out", str(cli), "--shard-size", "2", "--shuffle-seed", "0"]
    assert main(argv) == 0
    assert [s["episode_ids"] for s in json.loads((cli / "manifest.json").read_text())["shards"]] == [
        s["episode_ids"] for s in mixed["shards"]
    ]
    assert write_dataset(LiberoHDF5Source(libero_src), tmp_path / "mixed", shard_size=2, shuffle_seed=0) == mixed
    with pytest.raises(ValueError, match=r"order.json: .*shuffle_seed 0 there, 3 now"):
        write_dataset(LiberoHDF5Source(libero_src), tmp_path / "mixed", shard_size=2, shuffle_seed=3)
    assert write_dataset(LiberoHDF5Source(libero_src), tmp_path / "mixed", shard_size=2, shuffle_seed=0) == mixed
    with pytest.raises(ValueError, match=r"order.json: .*shard_size 2 there, 1 now"):
        write_dataset(LiberoHDF5Source(libero_src), tmp_path / "mixed", shard_size=1, shuffle_seed=0)
    (tmp_path / "kept" / "shards" / "order.json").unlink()  # a finished dataset whose order is unknown
    with pytest.raises(ValueError, match="without shards/order.json, so its episode order is unknown"):
        write_dataset(LiberoHDF5Source(libero_src), tmp_path / "kept", shard_size=2, shuffle_seed=None)


SPATIAL_TASK = "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate"
GOAL_TASK = "open_the_middle_drawer_of_the_cabinet"


def _bddl_language(suite, task):
    """The ``(:language ...)`` text of a task's BDDL file in the installed LIBERO (what problem_info holds)."""
    from vjepa_wam.sim.libero import ensure_libero_config

    text = (Path(ensure_libero_config()["bddl_files"]) / suite / f"{task}.bddl").read_text()
    return re.search(r"\(:language ([^)]*)\)", text).group(1).strip()


def test_prompts_are_the_benchmark_task_language_and_the_bddl_text_is_kept(tmp_path, capsys):
    from vjepa_wam.sim.libero import benchmark_tasks

    src = tmp_path / "src"
    bddl = _bddl_language("libero_spatial", SPATIAL_TASK)
    assert bddl.startswith("Pick the akita black bowl")  # the BDDL text, which rollouts do not send
    write_libero_hdf5(src / "libero_spatial" / f"{SPATIAL_TASK}_demo.hdf5", n_demos=2, T=8, image_size=16,
                      instruction=bddl, bddl_file=f"chiliocosm/bddl_files/libero_spatial/{SPATIAL_TASK}.bddl")
    write_libero_hdf5(src / "libero_goal_no_noops" / f"{GOAL_TASK}_demo.hdf5", n_demos=1, T=8, image_size=16,
                      regenerated=True)  # no problem_info at all: the task comes from the file name
    write_libero_hdf5(src / "mine" / "stack_the_cups_demo.hdf5", n_demos=1, T=8, image_size=16,
                      instruction="stack the cups")  # no benchmark task: its own text
    out = tmp_path / "out"
    assert main(["libero-hdf5", "--src", str(src), "--out", str(out)]) == 0
    out_text = capsys.readouterr().out
    assert "prompts: 2 files from LIBERO's benchmark task.language, 1 from their problem_info" in out_text
    episodes = {e.episode_id.split("__")[1]: e for e in iter_episodes(out)}
    spatial = episodes[f"{SPATIAL_TASK}_demo"]
    assert spatial.instructions == [
        "pick up the black bowl between the plate and the ramekin and place it on the plate"
    ]
    assert spatial.instructions == [benchmark_tasks()[SPATIAL_TASK].language]  # what LiberoEnv sends
    assert spatial.source["bddl_instruction"] == bddl and spatial.source["suite"] == "libero_spatial"
    assert episodes[f"{GOAL_TASK}_demo"].instructions == ["open the middle drawer of the cabinet"]
    assert episodes[f"{GOAL_TASK}_demo"].source["bddl_instruction"] is None
    assert episodes["stack_the_cups_demo"].instructions == ["stack the cups"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["source"]["prompts"]["benchmark_files"] == 2
    assert manifest["source"]["demos_per_suite"] == {"libero_goal": 1, "libero_spatial": 2, "none": 1}


def test_observations_stored_after_their_action_are_shifted_and_the_alignment_recorded(tmp_path):
    src = tmp_path / "src"
    after = write_libero_hdf5(src / "original_demo.hdf5", n_demos=1, T=12, image_size=16, seed=3,
                              alignment="observation_after_action")
    write_libero_hdf5(src / "regenerated_demo.hdf5", n_demos=1, T=12, image_size=16, seed=4)
    manifest = write_dataset(LiberoHDF5Source(src), tmp_path / "out")
    files = manifest["source"]["frame_alignment"]["files"]
    assert files["original_demo.hdf5"]["stored"] == "observation_after_action"
    assert files["regenerated_demo.hdf5"]["stored"] == "observation_before_action"
    assert files["original_demo.hdf5"]["mean |joint_states[t] - states[t+1]|"] == 0.0
    assert "shifted by one step" in manifest["source"]["frame_alignment"]["rule"]
    episodes = {e.episode_id: e for e in iter_episodes(tmp_path / "out")}
    ep = episodes["original_demo__demo_0"]
    with h5py.File(after) as f:
        demo = f["data/demo_0"]
        state = np.concatenate([demo["obs/ee_states"][()][:, :6], demo["obs/gripper_states"][()]], 1)
        np.testing.assert_allclose(ep.state, state[:-1], rtol=1e-6)  # the observation before action t ...
        np.testing.assert_allclose(ep.actions, demo["actions"][()][1:], rtol=1e-6)  # ... with action t
        np.testing.assert_array_equal(ep.frames["agentview"], demo["obs/agentview_rgb"][()][:-1, ::-1, ::-1])
    assert ep.length == 11 and ep.source["shifted"] and episodes["regenerated_demo__demo_0"].length == 12
    assert manifest["frames"] == 11 + 12


def test_an_alignment_that_cannot_be_told_is_one_error_and_can_be_given(libero_src, tmp_path):
    path = libero_src / "libero_goal" / "open_the_drawer_demo.hdf5"
    with h5py.File(path, "r+") as f:
        for demo in ("demo_0", "demo_1"):
            f[f"data/{demo}/states"][...] = np.random.default_rng(0).normal(size=f[f"data/{demo}/states"].shape)
    with pytest.raises(EpisodeError, match=r"open_the_drawer_demo.hdf5: episode -: key 'data/demo_i/states': cannot "
                                           r"tell whether each observation precedes or follows its action.*pass "
                                           r"--frame-alignment observation_after_action"):
        write_dataset(LiberoHDF5Source(libero_src), tmp_path / "out")
    out = tmp_path / "given"
    argv = ["libero-hdf5", "--src", str(libero_src), "--out", str(out),
            "--frame-alignment", "observation_before_action"]
    assert main(argv) == 0
    files = json.loads((out / "manifest.json").read_text())["source"]["frame_alignment"]["files"]
    assert files["libero_goal/open_the_drawer_demo.hdf5"] == {"stored": "observation_before_action",
                                                              "given": "--frame-alignment"}


def test_a_conversion_other_than_the_paper_set_is_reported(tmp_path, capsys, libero_src):
    src = tmp_path / "spatial"
    write_libero_hdf5(src / f"{SPATIAL_TASK}_demo.hdf5", n_demos=3, T=8, image_size=16,
                      instruction=_bddl_language("libero_spatial", SPATIAL_TASK))
    assert main(["libero-hdf5", "--src", str(src), "--out", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    assert ("note: this LIBERO conversion holds 3 episodes (libero_spatial 3) at 16x16 px; the paper trained on the "
            "1,693-demonstration, 256 px, no-op-filtered set (libero_spatial 432, libero_object 454, libero_goal 428, "
            "libero_10 379): see docs/integrity.md") in err
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["source"]["resolution"] == {"agentview": [[16, 16]], "wrist": [[16, 16]]}
    paper = manifest | {"source": {"demos_per_suite": dict(PAPER_SET)}, "keys": {"frames": {
        "agentview": {"shape": [None, 256, 256, 3]}, "wrist": {"shape": [None, 256, 256, 3]}}}}
    assert paper_set_note(paper) is None
    assert main(["libero-hdf5", "--src", str(libero_src), "--out", str(tmp_path / "mine")]) == 0
    assert "note:" not in capsys.readouterr().err  # no benchmark task: not LIBERO's data


@pytest.mark.integration
def test_the_alignment_of_real_libero_replays_is_measured_right(tmp_path):
    """Two replays in the real LIBERO simulator, recorded as LIBERO's create_dataset.py does (the observation
    returned by each step) and as the regenerated sets do (the observation before each step)."""
    from vjepa_wam.sim.base import quat_xyzw_to_axis_angle
    from vjepa_wam.sim.libero import LiberoEnv

    env = LiberoEnv("libero_spatial", 0, image_size=32, cameras=("agentview",))
    try:
        obs = env._env.set_init_state(env._init_states[0])
        rng = np.random.default_rng(0)
        actions = np.concatenate([rng.uniform(-0.6, 0.6, (16, 6)), -np.ones((16, 1))], 1)
        states, before, after = [], [], []
        for action in actions:
            states.append(env.sim.get_state().flatten())
            before.append(obs)
            obs, _, _, _ = env._env.step(action)
            after.append(obs)
    finally:
        env.close()
    (tmp_path / "src").mkdir()
    for name, recorded in (("after", after), ("before", before)):
        with h5py.File(tmp_path / "src" / f"{name}_demo.hdf5", "w") as f:
            demo = f.create_group("data/demo_0")
            demo["actions"], demo["states"] = actions, np.stack(states)
            demo["obs/agentview_rgb"] = np.stack([o["agentview_image"] for o in recorded])
            demo["obs/joint_states"] = np.stack([o["robot0_joint_pos"] for o in recorded])
            demo["obs/gripper_states"] = np.stack([o["robot0_gripper_qpos"] for o in recorded])
            demo["obs/ee_states"] = np.stack([np.concatenate([o["robot0_eef_pos"],
                                                              quat_xyzw_to_axis_angle(o["robot0_eef_quat"])])
                                              for o in recorded])
            f["data"].attrs["problem_info"] = json.dumps({"language_instruction": "replay"})
    source = LiberoHDF5Source(tmp_path / "src", views=("agentview_rgb",))
    assert source.facts(tmp_path / "src" / "after_demo.hdf5").alignment == "observation_after_action"
    assert source.facts(tmp_path / "src" / "before_demo.hdf5").alignment == "observation_before_action"
