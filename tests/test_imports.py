"""The project's import graph: no cycles, and the layers depend one way.

Every ``.py`` under ``vjepa_wam/``, ``data_prep/``, ``experiments/`` and ``benchmarks/`` is parsed with ``ast``;
every import statement counts, at module level or inside a function (a function-level import still makes the two
files depend on each other).  An edge goes from a file to each project file it imports: the module itself when the
name is a module, else the package's ``__init__``; ``from pkg import name`` adds ``pkg/name.py`` when that is
a submodule; importing ``a.b.c`` also runs ``a/__init__`` and ``a/b/__init__``, so those are edges too.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("vjepa_wam", "data_prep", "experiments", "benchmarks")
BOTTOM = ("vjepa_wam.nn", "vjepa_wam.core.io", "vjepa_wam.core.registry")  # import nothing of the project


def project_modules(root: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every .py under the project's packages."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _imported_names(tree: ast.AST, module: str, is_package: bool) -> Iterable[str]:
    """Dotted names an import statement asks for (relative imports resolved), anywhere in the file."""
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            yield stem
            yield from (f"{stem}.{alias.name}" for alias in node.names)


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the project modules it imports (parents' ``__init__`` included)."""
    modules = project_modules(root)
    graph: dict[str, set[str]] = {}
    for module, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        edges = set()
        for name in _imported_names(tree, module, path.name == "__init__.py"):
            parts = name.split(".")
            edges.update(".".join(parts[:i]) for i in range(1, len(parts) + 1) if ".".join(parts[:i]) in modules)
        edges.discard(module)
        # A package's __init__ is run by importing any of its submodules; that is not an edge of the submodule.
        graph[module] = {m for m in edges if not module.startswith(m + ".")}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as [a, b, ..., a], or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    for start in sorted(graph):
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt) :] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph[nxt])))
    return None


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    """Edges that point the wrong way between the project's layers."""
    rules = [
        ("vjepa_wam", "data_prep", "the package imports nothing of the converter tools"),
        ("vjepa_wam", "benchmarks", "the package imports nothing of the benchmarks"),
        ("vjepa_wam", "experiments", "the package imports nothing of the experiments"),
        ("data_prep", "experiments", "the converter tools import nothing of the experiments"),
        ("data_prep", "benchmarks", "the converter tools import nothing of the benchmarks"),
        ("vjepa_wam.encoders", "vjepa_wam.models", "encoders depend on nn/ only; models/ may import encoders/"),
        ("vjepa_wam.policy", "vjepa_wam.serve", "serve/ depends on the policy, never the reverse"),
    ]
    bad = []
    for module, targets in sorted(graph.items()):
        for target in sorted(targets):
            for bottom in BOTTOM:
                if _in(module, bottom) and not _in(target, bottom):
                    bad.append(f"{module} -> {target}: {bottom} is a bottom layer and imports nothing else of ours")
            bad.extend(
                f"{module} -> {target}: {why}" for src, dst, why in rules if _in(module, src) and _in(target, dst)
            )
    return bad


def test_the_project_has_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_layers_depend_one_way():
    assert layer_violations(import_graph()) == []


def test_the_graph_sees_module_and_function_level_imports():
    graph = import_graph()
    # benchmarks/latency.py imports the shared setup at module level, benchmarks/flops.py inside main(): both
    # must be edges, or the cycle test proves nothing.
    assert "benchmarks.setup" in graph["benchmarks.latency"]
    assert "benchmarks.setup" in graph["benchmarks.flops"]
    assert {"vjepa_wam.nn", "vjepa_wam.nn.attention"} <= graph["vjepa_wam.models.layers"]


@pytest.mark.parametrize("where", ["module", "function"])
def test_a_cycle_is_found_and_named(tmp_path, where):
    """A two-file cycle written in a copy of the layout is reported with both files."""
    for package in PACKAGES:
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    (tmp_path / "vjepa_wam" / "a.py").write_text("from vjepa_wam import b\n")
    body = "import vjepa_wam.a\n" if where == "module" else "def f():\n    from . import a\n    return a\n"
    (tmp_path / "vjepa_wam" / "b.py").write_text(body)
    (tmp_path / "vjepa_wam" / "c.py").write_text("from data_prep import x\n")
    (tmp_path / "data_prep" / "x.py").write_text("")
    graph = import_graph(tmp_path)
    assert find_cycle(graph) == ["vjepa_wam.a", "vjepa_wam.b", "vjepa_wam.a"]
    assert layer_violations(graph) == [
        "vjepa_wam.c -> data_prep: the package imports nothing of the converter tools",
        "vjepa_wam.c -> data_prep.x: the package imports nothing of the converter tools",
    ]


def test_the_policy_never_imports_serve_at_module_or_function_level(tmp_path):
    graph = import_graph()
    policy_files = [m for m in graph if _in(m, "vjepa_wam.policy")]
    assert {"vjepa_wam.policy.policy", "vjepa_wam.policy.request"} <= set(policy_files)
    assert [f"{m} -> {t}" for m in policy_files for t in graph[m] if _in(t, "vjepa_wam.serve")] == []
    assert "vjepa_wam.policy.request" in graph["vjepa_wam.serve.protocol"]  # the arrow that may exist
    for package in PACKAGES:  # the rule catches a function-level import in a copy of the layout
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    for package in ("policy", "serve"):
        (tmp_path / "vjepa_wam" / package).mkdir()
        (tmp_path / "vjepa_wam" / package / "__init__.py").write_text("")
    (tmp_path / "vjepa_wam" / "serve" / "protocol.py").write_text("")
    (tmp_path / "vjepa_wam" / "policy" / "x.py").write_text("def f():\n    from vjepa_wam.serve import protocol\n")
    assert layer_violations(import_graph(tmp_path)) == [
        "vjepa_wam.policy.x -> vjepa_wam.serve: serve/ depends on the policy, never the reverse",
        "vjepa_wam.policy.x -> vjepa_wam.serve.protocol: serve/ depends on the policy, never the reverse",
    ]
