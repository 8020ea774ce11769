"""The library's folders depend one way: the folder graph of ``vjepa_wam/`` has no cycle.

Built on the module graph of ``tests/test_imports.py`` (every import statement, module level or inside a function,
``from vjepa_wam.x import y`` and ``import vjepa_wam.x.y`` alike).  Each module maps to its folder node:
``vjepa_wam/<sub>/...`` is ``vjepa_wam.<sub>``; a module directly in ``vjepa_wam/`` (``io.py``, ``settings.py``,
``constants.py``, ``cli.py``, ...) is its own node, and the package's ``__init__`` is the node ``vjepa_wam``.  A
cycle between folders (``encoders -> data -> encoders``, even through function-level imports) fails the test,
named.  The library and the converter tools import nothing of ``experiments/`` or ``benchmarks/``
(``test_imports.layer_violations``).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.test_imports import PACKAGES, find_cycle, import_graph, layer_violations

LIBRARY = "vjepa_wam"
def folder_of(module: str) -> str:
    """The folder node of a library module (``vjepa_wam.sim.demo`` -> ``vjepa_wam.sim``; root modules: themselves)."""
    return ".".join(module.split(".")[:2])


def folder_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """Folder node -> the folder nodes its modules import (the library's own modules only; no self-edges)."""
    folders: dict[str, set[str]] = {}
    for module, targets in graph.items():
        if module.split(".")[0] != LIBRARY:
            continue
        src = folder_of(module)
        folders.setdefault(src, set()).update(
            folder_of(t) for t in targets if t.split(".")[0] == LIBRARY and folder_of(t) != src
        )
    for targets in list(folders.values()):
        for t in targets:
            folders.setdefault(t, set())
    return folders


def test_the_library_folders_have_no_cycle():
    cycle = find_cycle(folder_graph(import_graph()))
    assert cycle is None, "folder cycle in vjepa_wam/: " + " -> ".join(cycle)


def test_neither_library_nor_converters_import_experiments_or_benchmarks():
    bad = [v for v in layer_violations(import_graph())
           if v.split(" -> ")[1].split(".")[0] in ("experiments", "benchmarks")]
    assert bad == []


def _write(root: Path, files: dict[str, str]) -> None:
    for package in PACKAGES:
        (root / package).mkdir(exist_ok=True)
        (root / package / "__init__.py").write_text("")
    for rel, body in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.parent != root and not (path.parent / "__init__.py").exists():
            (path.parent / "__init__.py").write_text("")
        path.write_text(body)


@pytest.mark.parametrize("style", ["from", "import", "function"])
def test_a_folder_cycle_is_found_and_named(tmp_path, style):
    """Two folders whose files import each other (not a module cycle: four files) are reported as a folder cycle."""
    back = {"from": "from vjepa_wam.a.one import f\n", "import": "import vjepa_wam.a.one\n",
            "function": "def g():\n    from vjepa_wam.a import one\n    return one\n"}[style]
    _write(tmp_path, {"vjepa_wam/a/one.py": "def f():\n    pass\n", "vjepa_wam/a/two.py": "import vjepa_wam.b.three\n",
                      "vjepa_wam/b/three.py": "", "vjepa_wam/b/four.py": back})
    graph = import_graph(tmp_path)
    assert find_cycle(graph) is None  # no module cycle ...
    assert find_cycle(folder_graph(graph)) == ["vjepa_wam.a", "vjepa_wam.b", "vjepa_wam.a"]  # ... a folder cycle


def test_root_modules_are_their_own_nodes(tmp_path):
    """io.py importing nothing and cli.py importing a folder that imports io.py is no cycle."""
    _write(tmp_path, {"vjepa_wam/io.py": "", "vjepa_wam/cli.py": "from vjepa_wam.a import one\n",
                      "vjepa_wam/a/one.py": "from vjepa_wam.io import x\n"})
    folders = folder_graph(import_graph(tmp_path))
    assert folders["vjepa_wam.a"] == {"vjepa_wam.io"} and folders["vjepa_wam.cli"] == {"vjepa_wam.a"}
    assert find_cycle(folders) is None


@pytest.mark.parametrize("source", ["vjepa_wam/sim/x.py", "data_prep/x.py"])
@pytest.mark.parametrize("target", ["experiments", "benchmarks"])
def test_an_import_of_experiments_or_benchmarks_is_named(tmp_path, source, target):
    _write(tmp_path, {source: f"def f():\n    import {target}.y\n", f"{target}/y.py": ""})
    module = source.removesuffix(".py").replace("/", ".")
    bad = [v for v in layer_violations(import_graph(tmp_path)) if v.startswith(f"{module} -> {target}")]
    assert bad and all(target in v for v in bad)
