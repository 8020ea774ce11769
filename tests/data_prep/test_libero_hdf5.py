"""LIBERO HDF5 conversion: content, manifest, validation errors, resumable byte-identical shards."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

import data_prep.shards as prep_shards
from data_prep.cli import main
from data_prep.libero_hdf5 import LiberoHDF5Source
from data_prep.shards import EpisodeError, write_dataset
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
    assert plan == prep_shards.conversion_plan([LiberoHDF5Source(libero_src).refs()[i] for i in
                                                 prep_shards.episode_order(4, 0)], 0, 2, "npy")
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
