"""LIBERO-Plus: manifest parsing and per-category / pooled aggregation on a synthetic manifest.

The LIBERO-Plus package and its assets cannot be installed here, so its simulator is not run.
"""

from __future__ import annotations

import json

import pytest

from vjepa_wam.sim import list_episodes, summarize
from vjepa_wam.sim.evaluate import append_result, merge_results
from vjepa_wam.sim.libero_plus import CATEGORIES, TOTAL_TASKS, LiberoPlusEnv, load_manifest

NAMES = list(CATEGORIES)


def write_manifest(path, per_suite=14):
    """Two suites, categories cycling through all seven, ids 1..n as in task_classification.json."""
    data = {suite: [{"id": i + 1, "name": f"{suite}_task_{i + 1}", "category": NAMES[i % 7],
                     "difficulty_level": 1 + i % 3} for i in range(per_suite)]
            for suite in ("libero_spatial", "libero_goal")}
    path.write_text(json.dumps(data))
    return path


def test_listing_from_the_manifest(tmp_path):
    manifest = write_manifest(tmp_path / "task_classification.json")
    episodes = list_episodes("libero_plus", manifest=str(manifest))
    assert len(episodes) == 28 and len({e.episode_id for e in episodes}) == 28
    first = episodes[0]
    assert first.env_kwargs == {"suite": "libero_spatial", "task_id": 0} and first.init_state == 0 and first.seed == 7
    assert first.category == "camera" and first.suite == "libero_plus/libero_spatial"
    assert {e.category for e in episodes} == set(CATEGORIES.values()) and len(CATEGORIES) == 7
    light = list_episodes("libero_plus", manifest=str(manifest), categories=["light", "Sensor Noise"],
                          suites=["libero_goal"])
    assert {e.category for e in light} == {"light", "noise"} and len(light) == 4
    assert [e.task for e in list_episodes("libero_plus", tasks=["libero_goal_task_3"], manifest=str(manifest))] == \
        ["libero_goal_task_3"]
    assert TOTAL_TASKS == 10_030


def test_manifest_errors_name_the_problem(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"libero_spatial": [{"id": 1, "name": "x", "category": "Weather"}]}))
    with pytest.raises(ValueError, match="Weather"):
        load_manifest(bad)
    bad.write_text(json.dumps({"libero_spatial": [{"id": 2, "name": "x", "category": NAMES[0]}]}))
    with pytest.raises(ValueError, match="without gaps"):
        load_manifest(bad)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_manifest(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="one episode per task"):
        LiberoPlusEnv.episodes(episodes_per_task=5, manifest=str(write_manifest(tmp_path / "m.json")))


def test_per_category_and_pooled_aggregation(tmp_path):
    episodes = list_episodes("libero_plus", manifest=str(write_manifest(tmp_path / "m.json")))
    # success pattern: camera tasks always fail, layout tasks always succeed, others alternate by id
    records = []
    for k, e in enumerate(episodes):
        success = {"camera": False, "layout": True}.get(e.category, k % 2 == 0)
        records.append({"episode_id": e.episode_id, "suite": e.suite, "task": e.task, "category": e.category,
                        "success": success})
    tables = summarize(records)
    assert tables["per_category"]["camera"] == {"episodes": 4, "successes": 0, "success_rate": 0.0, "lost": 0}
    assert tables["per_category"]["layout"]["success_rate"] == 1.0
    expected = sum(r["success"] for r in records) / len(records)
    assert tables["pooled"]["success_rate"] == expected and tables["pooled"]["episodes"] == 28
    assert set(tables["per_suite"]) == {"libero_plus/libero_spatial", "libero_plus/libero_goal"}
    for half, chunk in enumerate((records[:11], records[11:])):  # two shards merge to the same tables
        for record in chunk:
            append_result(tmp_path / f"shard{half}.jsonl", record)
    assert merge_results([tmp_path / "shard0.jsonl", tmp_path / "shard1.jsonl"]) == tables
