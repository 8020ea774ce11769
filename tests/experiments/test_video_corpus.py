"""The pretraining corpus generator: randomized scenes and motions off the task's layout, a labeled probe split."""

from __future__ import annotations

import pytest

import json

import numpy as np

from experiments import video_corpus
from experiments.pretraining.corpus import caption, load_split
from vjepa_wam.sim.demo import CELL_Y, ROW_X, TARGETS


@pytest.mark.integration
def test_the_corpus_randomizes_scenes_and_motions_and_the_probe_split_is_the_task(tmp_path):
    manifest = video_corpus.generate(tmp_path, episodes=2, probe_episodes=1, varied_probe_episodes=1)
    assert [s["episodes"] for s in manifest["corpus"]] == [2] and [s["episodes"] for s in manifest["probe"]] == [1]
    corpus, probe = load_split(tmp_path, "corpus"), load_split(tmp_path, "probe")
    (varied,) = load_split(tmp_path, "probe_varied")
    frames = video_corpus.EPISODE_STEPS // video_corpus.FRAME_STRIDE + 1
    for episode in corpus:
        meta = episode.meta
        assert episode.frames_FHWC.shape == (frames, 64, 64, 3) and len(meta["eef"]) == len(meta["objects"]) == frames
        assert 2 <= len(meta["colours"]) <= 5 and all(len(o) == len(meta["colours"]) for o in meta["objects"])
        eef = np.asarray(meta["eef"])
        assert np.linalg.norm(eef[-1] - eef[0]) > 0.03  # the gripper moved
        cubes = np.asarray(meta["objects"][0])[:2, :2]  # red and green: anywhere, not in their rows
        assert np.abs(cubes[:, 0] - np.asarray(list(ROW_X.values()))).max() > 0.02
        assert caption(meta, 0, 8).startswith("the gripper ")
    assert np.abs(corpus[0].frames_FHWC[0].astype(int) - corpus[1].frames_FHWC[0]).mean() > 10  # other looks
    (episode,) = probe
    cells = episode.meta["cells"]
    assert set(cells) == set(TARGETS) and all(0 <= c < len(CELL_Y) for c in cells.values())
    assert episode.frames_FHWC.shape[0] == len(episode.meta["eef"]) == video_corpus.PROBE_STEPS // 4 + 1
    assert episode.meta["seed"] == video_corpus.PROBE_SEED_OFFSET
    assert varied.meta["seed"] == video_corpus.PROBE_VARIED_SEED_OFFSET and set(varied.meta["cells"]) == set(TARGETS)
    assert np.abs(varied.frames_FHWC[0].astype(int) - episode.frames_FHWC[0]).mean() > 10  # another look
    stamps = {p.name: p.stat().st_mtime for p in tmp_path.glob("*.tar")}
    again = video_corpus.generate(tmp_path, episodes=2, probe_episodes=1, varied_probe_episodes=1)  # resumes
    assert {p.name: p.stat().st_mtime for p in tmp_path.glob("*.tar")} == stamps
    assert again["corpus"] == manifest["corpus"] and json.loads((tmp_path / "manifest.json").read_text())["probe"]
