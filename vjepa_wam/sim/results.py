"""Rollout results: the JSONL of per-episode records and the success tables computed from them.

One record per episode (``RESULT_KEYS``), appended and fsynced as each finishes, so an interrupted evaluation
resumes from its file and any set of files (shards of one evaluation) merges into the tables of one unsharded run.
``success_rate`` and ``task_mean`` count policy outcomes; episodes the simulator lost on every attempt (``lost``,
see ``vjepa_wam.sim.evaluate``) are counted apart in every table.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vjepa_wam.core.io import append_jsonl

RESULT_KEYS = ("episode_id", "suite", "task", "category", "seed", "init_state", "instruction", "success", "steps",
               "seconds", "failure_reason", "lost", "infra_failures", "jerk")


# -- JSONL results ------------------------------------------------------------------------------------
def read_results(path: str | Path) -> list[dict[str, Any]]:
    """Records of a results JSONL (empty when missing).  A torn last line (interrupted write) is cut off."""
    path = Path(path)
    if not path.exists():
        return []
    raw = path.read_bytes()
    if raw and not raw.endswith(b"\n"):
        raw = raw[: raw.rfind(b"\n") + 1]
        with open(path, "r+b") as handle:
            handle.truncate(len(raw))
    records = []
    for number, line in enumerate(raw.decode().splitlines(), start=1):
        if line.strip():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise ValueError(f"{path}:{number}: not a JSON record ({err})") from err
    return records


def append_result(path: Path, record: Mapping[str, Any]) -> None:
    append_jsonl(path, record)


# -- tables --------------------------------------------------------------------------------------------
def is_lost(record: Mapping[str, Any]) -> bool:
    """An episode the simulator lost on every attempt (no policy outcome).  Records written before episodes
    could be lost have no ``lost`` key: they are policy outcomes."""
    return bool(record.get("lost", False))


def _rate(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Success over the policy outcomes; ``lost`` episodes are counted apart."""
    decided = [r for r in records if not is_lost(r)]
    successes = sum(bool(r["success"]) for r in decided)
    rate = {"episodes": len(decided), "successes": successes,
            "success_rate": successes / len(decided) if decided else 0.0, "lost": len(records) - len(decided)}
    jerks = [r["jerk"] for r in decided if r.get("jerk") is not None]  # records of the episode loop carry one
    if jerks:
        rate["jerk"] = sum(jerks) / len(jerks)  # mean |second difference| of the executed actions
    return rate


def _group(records: Iterable[Mapping[str, Any]], key: Any) -> dict[str, list[Mapping[str, Any]]]:
    groups: dict[str, list[Mapping[str, Any]]] = defaultdict(list)
    for record in records:
        name = key(record)
        if name:
            groups[name].append(record)
    return dict(sorted(groups.items()))


def summarize(records: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Success tables: pooled, per suite (with the mean of its task rates), per task, per category.

    ``task_mean`` is the macro average over tasks (LIBERO suites, RoboCasa-GR1); ``success_rate`` pools
    episodes (LIBERO-Plus overall).  They agree when every task has the same number of episodes.  Both count
    policy outcomes only; ``lost`` counts the episodes the simulator lost (a task with no outcome is left out of
    ``task_mean``).
    """
    records = list(records)
    per_task = {name: _rate(group) for name, group in _group(records, lambda r: f"{r['suite']}/{r['task']}").items()}
    per_suite = {}
    for suite, group in _group(records, lambda r: r["suite"]).items():
        tasks = [per_task[f"{suite}/{t}"] for t in sorted({r["task"] for r in group})]
        per_suite[suite] = {**_rate(group), "task_mean": _task_mean(tasks)}
    return {
        "pooled": {**_rate(records), "task_mean": _task_mean(list(per_task.values()))},
        "per_suite": per_suite,
        "per_task": per_task,
        "per_category": {name: _rate(group) for name, group in _group(records, lambda r: r.get("category")).items()},
    }


def _task_mean(tasks: Sequence[Mapping[str, Any]]) -> float:
    rates = [t["success_rate"] for t in tasks if t["episodes"]]
    return float(np.mean(rates)) if rates else 0.0


def latest_records(records: Iterable[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The last record of every episode id (a rerun or retried episode keeps its newest), sorted by id."""
    latest = {r["episode_id"]: r for r in records}  # a rerun episode keeps its last record
    return [latest[k] for k in sorted(latest)]


def merge_results(paths: Iterable[str | Path]) -> dict[str, Any]:
    """Tables of the union of several JSONL files (shards), identical to those of one unsharded run."""
    records: list[Mapping[str, Any]] = []
    for path in paths:
        if not Path(path).exists():
            raise FileNotFoundError(f"results file {path} does not exist")
        records.extend(read_results(path))
    return summarize(latest_records(records))
