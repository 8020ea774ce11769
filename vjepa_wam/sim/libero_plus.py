"""LIBERO-Plus: 10,030 perturbed LIBERO tasks in seven categories, one episode each, LIBERO's protocol.

LIBERO-Plus (public repo sylvestf/LIBERO-plus) is a drop-in replacement of the ``libero`` package with
extra assets.  Its manifest ``libero/libero/benchmark/task_classification.json`` maps each base suite
(libero_spatial, libero_object, libero_goal, libero_10) to a list of ``{"id", "name", "category",
"difficulty_level"}`` where ``id`` is 1-based in the suite's task order (task index = id - 1) and the
categories are "Camera Viewpoints", "Robot Initial States", "Language Instructions", "Light Conditions",
"Background Textures", "Sensor Noise", "Objects Layout".  Each task runs once from its first init state
with the LIBERO settings (seed 7, settling, 16-of-32 execution, the suite's step limit); the overall score
pools all tasks, and each category has its own rate (``evaluate.summarize``).

Its perturbations live in the package itself (bddl variants, robot variants, observation noise applied in
its env wrapper), so the adapter is :class:`~vjepa_wam.sim.libero.LiberoEnv` run against that package;
only the listing differs.  Workers for it should use an interpreter where LIBERO-Plus replaces ``libero``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from vjepa_wam.sim.base import EpisodeSpec
from vjepa_wam.sim.libero import LIBERO_SUITES, LiberoEnv, _package_dir

# manifest category name -> short name used in tables and TensorBoard tags (column order of the paper's
# LIBERO-Plus table)
CATEGORIES = {
    "Camera Viewpoints": "camera",
    "Robot Initial States": "robot_init",
    "Language Instructions": "language",
    "Light Conditions": "light",
    "Background Textures": "texture",
    "Sensor Noise": "noise",
    "Objects Layout": "layout",
}
TOTAL_TASKS = 10_030
MANIFEST_RELATIVE = Path("libero") / "benchmark" / "task_classification.json"


def default_manifest() -> Path:
    """The manifest of the installed LIBERO-Plus package."""
    package = _package_dir("libero")
    path = package / MANIFEST_RELATIVE if package is not None else None
    if path is None or not path.exists():
        raise FileNotFoundError(f"no LIBERO-Plus manifest at {path}: install LIBERO-Plus (it replaces 'libero') "
                                "or pass manifest='/path/to/task_classification.json'")
    return path


def load_manifest(path: str | Path) -> dict[str, list[dict[str, Any]]]:
    """Parses and validates a LIBERO-Plus manifest: suite -> entries with id, name, category."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"LIBERO-Plus manifest {path} does not exist")
    data = json.loads(path.read_text())
    if not isinstance(data, Mapping):
        raise TypeError(f"{path}: expected a JSON object mapping suites to task lists")
    for suite, entries in data.items():
        if suite not in LIBERO_SUITES:
            raise ValueError(f"{path}: unknown suite {suite!r}; expected some of {list(LIBERO_SUITES)}")
        for entry in entries:
            missing = {"id", "name", "category"} - set(entry)
            if missing:
                raise ValueError(f"{path}: {suite} entry {entry} lacks {sorted(missing)}")
            if entry["category"] not in CATEGORIES:
                raise ValueError(f"{path}: {suite} task {entry['id']} has unknown category {entry['category']!r}; "
                                 f"expected one of {list(CATEGORIES)}")
        ids = sorted(int(e["id"]) for e in entries)
        if ids != list(range(1, len(ids) + 1)):
            raise ValueError(f"{path}: {suite} task ids must be 1..{len(ids)} without gaps")
    return {suite: list(entries) for suite, entries in data.items()}


class LiberoPlusEnv(LiberoEnv):
    """A LIBERO-Plus task: LIBERO's adapter and protocol against the LIBERO-Plus package.

    Args: as :class:`~vjepa_wam.sim.libero.LiberoEnv` (``task_id`` indexes the suite's 2,402-2,591 tasks).
    """

    def _benchmark(self) -> Any:
        suite = super()._benchmark()
        if suite.n_tasks <= self.protocol.tasks_per_suite:
            raise FileNotFoundError(f"the installed 'libero' has {suite.n_tasks} tasks in {self.suite}: it is plain "
                                    "LIBERO, not LIBERO-Plus")
        return suite

    @classmethod
    def episodes(cls, tasks: Sequence[str] | None = None, episodes_per_task: int | None = None,
                 suites: Sequence[str] = LIBERO_SUITES, manifest: str | None = None,
                 categories: Sequence[str] | None = None, **options: Any) -> list[EpisodeSpec]:
        """One episode per manifest task (init state 0), optionally filtered by suite, task name or category."""
        if options:
            raise ValueError(f"unknown LIBERO-Plus listing options {sorted(options)}")
        if episodes_per_task not in (None, 1):
            raise ValueError(f"LIBERO-Plus runs one episode per task; got episodes_per_task={episodes_per_task}")
        wanted = {CATEGORIES.get(c, c) for c in categories} if categories else None
        if wanted and not wanted <= set(CATEGORIES.values()):
            raise ValueError(f"unknown categories {sorted(wanted - set(CATEGORIES.values()))}; "
                             f"expected some of {list(CATEGORIES.values())}")
        data = load_manifest(manifest or default_manifest())
        chosen = set(map(str, tasks)) if tasks is not None else None
        episodes = []
        for suite in suites:
            for entry in sorted(data.get(suite, []), key=lambda e: int(e["id"])):
                category = CATEGORIES[entry["category"]]
                if (wanted and category not in wanted) or (chosen and entry["name"] not in chosen
                                                           and str(entry["id"]) not in chosen):
                    continue
                task_id = int(entry["id"]) - 1
                episodes.append(EpisodeSpec(f"libero_plus/{suite}/{int(entry['id']):04d}", f"libero_plus/{suite}",
                                            entry["name"], category=category, seed=cls.protocol.seed, init_state=0,
                                            env_kwargs={"suite": suite, "task_id": task_id}))
        return episodes
