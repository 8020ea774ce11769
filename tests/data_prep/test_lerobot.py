"""LeRobot v2.1 / v3.0 conversion (real MP4s written by PyAV), presets, fps and key validation."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from data_prep.cli import main
from data_prep.lerobot import LeRobotSource
from data_prep.shards import EpisodeError, write_dataset
from data_prep.testing import GR1_MODALITY, LeRobotSpec, synthetic_frames, write_lerobot_dataset
from vjepa_wam.data.shards import iter_episodes

DROID_KEYS = (
    "observation.images.exterior_1_left",
    "observation.images.exterior_2_left",
    "observation.images.wrist_left",
)


def _episode_rows(root, version, ep):
    if version == "v3.0":
        table = pq.read_table(sorted((root / "data/chunk-000").glob("file-*.parquet"))[ep // 2]).to_pydict()
        rows = [i for i, e in enumerate(table["episode_index"]) if e == ep]
        return {k: [v[i] for i in rows] for k, v in table.items()}
    return pq.read_table(root / f"data/chunk-000/episode_{ep:06d}.parquet").to_pydict()


@pytest.mark.parametrize("version, codec", [("v2.1", "h264"), ("v3.0", "h264"), ("v3.0", "av1")])
def test_libero_port_round_trip(tmp_path, version, codec):
    # v3.0: two episodes per data / video file, so episode 1 starts mid-file and episode 2 opens file 1
    spec = LeRobotSpec(version=version, n_episodes=3, T=[9, 7, 11], image_size=32, codec=codec, episodes_per_file=2)
    src = write_lerobot_dataset(tmp_path / "src", spec)
    out = tmp_path / "out"
    assert main(["lerobot", "--src", str(src), "--out", str(out), "--preset", "libero", "--shard-size", "2"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["episodes"] == 3 and manifest["frames"] == 27 and manifest["views"] == ["agentview", "wrist"]
    assert manifest["source"]["layout"] == f"lerobot-{version}"
    assert any(k.endswith(".mp4") for k in manifest["source_files"])
    episodes = list(iter_episodes(out))
    assert [e.length for e in episodes] == [9, 7, 11]
    for i, ep in enumerate(episodes):
        rows = _episode_rows(src, version, i)
        np.testing.assert_allclose(ep.state, np.asarray(rows["observation.state"]), rtol=1e-6)
        np.testing.assert_allclose(ep.actions, np.asarray(rows["action"]), rtol=1e-6)
        assert ep.instructions == [spec.instructions[i % 2]]
        for view, v in (("agentview", 0), ("wrist", 1)):
            reference = synthetic_frames(spec.lengths[i], 32, i, v).astype(np.float32)
            error = np.abs(ep.frames[view].astype(np.float32) - reference).mean()
            assert error < 6.0, (view, i, error)  # lossy codec, but these are this episode's frames
            other = synthetic_frames(spec.lengths[i], 32, (i + 1) % 3, v).astype(np.float32)
            assert np.abs(ep.frames[view].astype(np.float32) - other).mean() > 3 * error


def test_declared_fps_mismatch_names_declared_and_expected_rates(tmp_path):
    # info.json says 10; the timestamps run at 20 (the data's rate)
    src = write_lerobot_dataset(tmp_path / "src", LeRobotSpec(fps=20.0, declared_fps=10.0, n_episodes=1, T=8))
    with pytest.raises(ValueError, match=r"info.json: it declares fps 10, but the libero preset expects 20 fps\. "
                                         r"If the data runs at 20 Hz .* pass --fps 20"):
        LeRobotSource(src, preset="libero")
    with pytest.raises(EpisodeError) as info:  # no preset: the timestamps contradict info.json
        write_dataset(LeRobotSource(src), tmp_path / "out")
    msg = str(info.value)
    assert "episode_000000.parquet" in msg and "episode 0" in msg and "'timestamp'" in msg
    assert "the timestamps measure 20 fps but meta/info.json declares fps 10: pass --fps" in msg
    with pytest.raises(EpisodeError, match="measure 20 fps but meta/info.json declares fps 10 and --fps says 30"):
        write_dataset(LeRobotSource(src, fps=30.0), tmp_path / "out30")


@pytest.mark.parametrize("timestamps", [20.0, 10.0], ids=["timestamps-at-the-data-rate", "timestamps-as-declared"])
def test_fps_override_converts_and_is_recorded(tmp_path, timestamps):
    # LeRobot ports of LIBERO declare 10 fps for 20 Hz data, and mostly write their timestamps from that declaration
    src = write_lerobot_dataset(tmp_path / "src", LeRobotSpec(fps=timestamps, declared_fps=10.0, n_episodes=2, T=8))
    out = tmp_path / "out"
    assert main(["lerobot", "--src", str(src), "--out", str(out), "--preset", "libero", "--fps", "20"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["fps"] == 20.0
    assert manifest["source"].items() >= {"fps": 20.0, "declared_fps": 10.0, "fps_overridden": True}.items()
    assert [e.fps for e in iter_episodes(out)] == [20.0, 20.0] and [e.length for e in iter_episodes(out)] == [8, 8]
    plain = write_dataset(LeRobotSource(write_lerobot_dataset(tmp_path / "ok", LeRobotSpec(n_episodes=1, T=8))),
                          tmp_path / "ok_out")
    assert plain["source"]["fps_overridden"] is False and plain["source"]["declared_fps"] == 20.0


def test_missing_key_nan_and_video_length(tmp_path):
    src = write_lerobot_dataset(tmp_path / "src", LeRobotSpec(n_episodes=2, T=8))
    with pytest.raises(EpisodeError, match=r"episode 0: key 'observation.joints': missing column"):
        write_dataset(LeRobotSource(src, state_key="observation.joints"), tmp_path / "a")
    path = src / "data/chunk-000/episode_000001.parquet"
    table = pq.read_table(path).to_pydict()
    table["action"][3][2] = float("inf")
    import pyarrow as pa

    pq.write_table(pa.table(table), path)
    with pytest.raises(
        EpisodeError, match=r"episode_000001.parquet: episode \S+000001: key 'action': non-finite value inf at frame 3"
    ):
        write_dataset(LeRobotSource(src, preset="libero"), tmp_path / "b")
    manifest = write_dataset(LeRobotSource(src, preset="libero"), tmp_path / "c", skip_bad=True)
    assert manifest["episodes"] == 1 and manifest["skipped"][0]["key"] == "action"
    episodes = [json.loads(line) for line in (src / "meta/episodes.jsonl").read_text().splitlines()]
    episodes[0]["length"] = 9  # metadata claims more rows than the parquet / video hold
    (src / "meta/episodes.jsonl").write_text("".join(json.dumps(e) + "\n" for e in episodes))
    with pytest.raises(EpisodeError, match=r"episode 0: key 'length': 8 rows but the episode metadata says 9"):
        write_dataset(LeRobotSource(src, preset="libero"), tmp_path / "d")


def test_wrong_state_width_for_preset(tmp_path):
    src = write_lerobot_dataset(tmp_path / "src", LeRobotSpec(n_episodes=1, T=6, state_dim=6))
    with pytest.raises(EpisodeError, match=r"key 'observation.state': shape \(6, 6\): expected last dimension 8"):
        write_dataset(LeRobotSource(src, preset="libero"), tmp_path / "out")


def test_droid_preset_three_views_three_instructions(tmp_path):
    spec = LeRobotSpec(
        version="v3.0", n_episodes=2, T=9, fps=15.0, image_keys=DROID_KEYS, action_dim=8, droid_instructions=True
    )
    src = write_lerobot_dataset(tmp_path / "src", spec)
    manifest = write_dataset(LeRobotSource(src, preset="droid"), tmp_path / "out")
    assert manifest["views"] == ["exterior_1_left", "exterior_2_left", "wrist_left"] and manifest["fps"] == 15.0
    ep = next(iter_episodes(tmp_path / "out"))
    assert ep.instructions == ["pick up the red cube", "pick up the red cube please"]  # the empty third dropped


def test_gr1_preset_slices_modality(tmp_path):
    spec = LeRobotSpec(
        n_episodes=2,
        T=6,
        image_keys=("observation.images.ego_view",),
        state_dim=44,
        action_dim=44,
        modality=GR1_MODALITY,
    )
    src = write_lerobot_dataset(tmp_path / "src", spec)
    manifest = write_dataset(LeRobotSource(src, preset="gr1"), tmp_path / "out")
    assert manifest["keys"]["state"]["shape"] == [None, 29] and manifest["views"] == ["ego_view"]
    ep = next(iter_episodes(tmp_path / "out"))
    raw = np.asarray(_episode_rows(src, "v2.1", 0)["observation.state"])
    kept = np.concatenate([raw[:, 0:7], raw[:, 22:29], raw[:, 7:13], raw[:, 29:35], raw[:, 41:44]], 1)
    np.testing.assert_allclose(ep.state, kept, rtol=1e-6)
    assert ep.instructions == ["pick up the red cube"]
    (src / "meta/modality.json").unlink()
    with pytest.raises(FileNotFoundError, match="modality.json"):
        LeRobotSource(src, preset="gr1")


def test_a_libero_port_other_than_the_paper_set_is_reported(tmp_path, capsys):
    src = write_lerobot_dataset(tmp_path / "src", LeRobotSpec(n_episodes=2, T=8, image_size=32))
    assert main(["lerobot", "--src", str(src), "--out", str(tmp_path / "out"), "--preset", "libero"]) == 0
    assert "note: this LIBERO conversion holds 2 episodes (all suites 2) at 32x32 px; the paper trained on the 1,693-" \
        in capsys.readouterr().err
    assert main(["lerobot", "--src", str(src), "--out", str(tmp_path / "plain")]) == 0
    assert "note:" not in capsys.readouterr().err  # not converted as LIBERO
