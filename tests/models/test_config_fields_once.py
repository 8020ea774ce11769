"""The model's settings are declared once, in ``vjepa_wam/models/config.py: WAMConfig``.

Every ``.py`` under vjepa_wam/, data_prep/, experiments/ and benchmarks/ (models/ excepted: the configs live there)
is parsed; a function or method parameter, a class attribute or an argparse ``add_argument("--flag", default=...)``
that declares a WAMConfig field (or a model-specific PredictorConfig / ActionExpertConfig field) WITH A DEFAULT is a
second home of that fact and fails here.  A default of ``None`` ("not given") declares no value and is not counted.
Names that are a different fact where they occur are listed in ``ALLOWED``, each with the reason.
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

from vjepa_wam.models import ActionExpertConfig, PredictorConfig
from vjepa_wam.models.config import WAMConfig

REPO = Path(__file__).resolve().parents[2]
SCANNED = ("vjepa_wam", "data_prep", "experiments", "benchmarks")
SKIPPED = ("vjepa_wam/models",)
# the sub-configs' fields that name a fact of this model only (depth, dim, heads ... are every network's words)
MODEL_SPECIFIC = {"cond_heads", "future_queries", "canonical_grid", "time_embed_dim", "grad_checkpointing"}

_RENDER_SIDE = "the side of the frames rendered / stored / sent, which the encoder resizes to its own input size"
_SIM_WIDTHS = "the simulated robot's own state / action widths, which a policy's must match (checked at rollout)"
_PRETRAINED = "the encoder being pretrained (a study of the encoder itself, before any world-action model)"
ALLOWED: dict[tuple[str, str], str] = {
    **{(path, "image_size"): _RENDER_SIDE for path in (
        "vjepa_wam/sim/demo.py", "vjepa_wam/sim/robocasa_gr1.py", "data_prep/libero_expert.py",
        "data_prep/testing.py", "experiments/demo_gen.py", "experiments/libero_cpu.py", "experiments/video_corpus.py",
        "benchmarks/data.py", "benchmarks/integrity.py", "benchmarks/render.py", "benchmarks/serve_soak.py",
    )},  # fmt: skip
    **{(path, name): _SIM_WIDTHS for path in ("vjepa_wam/sim/libero.py", "vjepa_wam/sim/robocasa_gr1.py")
       for name in ("state_dim", "action_dim")},
    **{(path, "encoder"): _PRETRAINED for path in (
        "experiments/pretraining/contrastive.py", "experiments/pretraining/dino.py", "experiments/pretraining/jepa.py",
        "experiments/pretraining/module.py", "experiments/pretraining/vae.py",
    )},  # fmt: skip
    ("experiments/pretraining/contrastive.py", "text_encoder"): "the text tower of the contrastive encoder study",
    ("vjepa_wam/sim/libero.py", "chunk"): "the paper's LIBERO evaluation protocol as recorded (not the policy's)",
    ("vjepa_wam/sim/robocasa_gr1.py", "chunk"): "the RoboCasa-GR1 evaluation protocol's chunk",
    ("vjepa_wam/sim/demo.py", "blind"): "the demo task renders black frames (the data side of the blind control)",
    ("experiments/demo_gen.py", "blind"): "demonstrations stored with black frames (the blind control's data)",
    ("vjepa_wam/core/io.py", "chunk"): "the read-buffer size of a file hash",
    ("data_prep/libero_hdf5.py", "views"): "the HDF5 observation keys of the source files, not camera names",
    ("data_prep/cli.py", "views"): "the HDF5 observation keys of the LIBERO converter",
    ("benchmarks/render.py", "views"): "the demo task's cameras to render",
    ("data_prep/testing.py", "encoder"): "the tiny encoder whose weights a test fixture writes",
    ("data_prep/testing.py", "text_encoder"): "the tiny text encoder of a test fixture's text embeddings",
    ("data_prep/testing.py", "chunk"): "the chunk of a test fixture's latent cache",
    ("data_prep/testing.py", "state_dim"): "the widths a fixture LeRobot dataset is written with",
    ("data_prep/testing.py", "action_dim"): "the widths a fixture LeRobot dataset is written with",
    ("experiments/demo.py", "encoder"): "read, not declared: ENCODER is configs/demo.yaml's (wam_of_configs)",
}


def model_field_names() -> set[str]:
    names = {f.name for f in dataclasses.fields(WAMConfig)}
    sub = {f.name for cls in (PredictorConfig, ActionExpertConfig) for f in dataclasses.fields(cls)}
    return names | (sub & MODEL_SPECIFIC)


def _declares_value(default: ast.expr | None) -> bool:
    if default is None or (isinstance(default, ast.Constant) and default.value is None):
        return False
    if isinstance(default, ast.Call) and getattr(default.func, "id", getattr(default.func, "attr", "")) == "field":
        return any(k.arg in ("default", "default_factory") for k in default.keywords)  # field(kw_only=True): none
    return True


def redeclarations(source: str, path: str, names: set[str]) -> list[tuple[str, int, str]]:
    """(path, line, name) of every model field ``source`` declares with a default (see the module docstring)."""
    found = []
    for node in ast.walk(ast.parse(source, filename=path)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            a = node.args
            positional = a.posonlyargs + a.args
            pairs = list(zip(positional[len(positional) - len(a.defaults):], a.defaults)) + list(
                zip(a.kwonlyargs, a.kw_defaults))
            found += [(path, arg.lineno, arg.arg) for arg, d in pairs if arg.arg in names and _declares_value(d)]
        elif isinstance(node, ast.ClassDef):
            for stmt in node.body:
                if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
                    targets, value = [stmt.target], stmt.value
                elif isinstance(stmt, ast.Assign):
                    targets, value = [t for t in stmt.targets if isinstance(t, ast.Name)], stmt.value
                else:
                    continue
                found += [(path, stmt.lineno, t.id) for t in targets if t.id in names and _declares_value(value)]
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "add_argument":
            default = next((k.value for k in node.keywords if k.arg == "default"), None)
            for flag in node.args:
                if isinstance(flag, ast.Constant) and isinstance(flag.value, str) and flag.value.startswith("--"):
                    name = flag.value[2:].replace("-", "_")
                    if name in names and _declares_value(default):
                        found.append((path, node.lineno, name))
    return found


def _scanned_files() -> list[Path]:
    files = [p for root in SCANNED for p in sorted((REPO / root).rglob("*.py"))]
    return [p for p in files if not p.relative_to(REPO).as_posix().startswith(SKIPPED)]


def _message(hits: list[tuple[str, int, str]]) -> str:
    return "\n".join(f"{path}:{line}: '{name}' declared with a default: read it from WAMConfig (or, if it is a "
                     f"different fact there, say why in ALLOWED)" for path, line, name in hits)


def test_model_fields_are_declared_once():
    names = model_field_names()
    hits = []
    for p in _scanned_files():
        rel = p.relative_to(REPO).as_posix()
        hits += [h for h in redeclarations(p.read_text(), rel, names) if (rel, h[2]) not in ALLOWED]
    assert not hits, _message(hits)


def test_every_allowed_site_still_declares_its_name():
    """An entry whose site no longer declares the name is stale (the allowlist only shrinks)."""
    names = model_field_names()
    declared = {(p.relative_to(REPO).as_posix(), h[2]) for p in _scanned_files()
                for h in redeclarations(p.read_text(), p.relative_to(REPO).as_posix(), names)}
    assert set(ALLOWED) <= declared, sorted(set(ALLOWED) - declared)


def test_a_planted_redeclaration_fails(tmp_path):
    planted = tmp_path / "planted.py"
    planted.write_text(
        "import argparse\n"
        "from dataclasses import dataclass\n\n"
        "def run(root, chunk: int = 32, *, encoder='vjepa2_tiny', views=None):\n    pass\n\n"
        "@dataclass\nclass Bench:\n    euler_steps: int = 10\n    name: str = 'x'\n"
        "    blind: bool = field(kw_only=True)\n"
        "ap = argparse.ArgumentParser()\nap.add_argument('--image-size', type=int, default=224)\n"
        "ap.add_argument('--future-queries', default=True)\nap.add_argument('--views', nargs='+')\n"
    )
    hits = redeclarations(planted.read_text(), "planted.py", model_field_names())
    assert sorted(hits) == [("planted.py", 4, "chunk"), ("planted.py", 4, "encoder"), ("planted.py", 9, "euler_steps"),
                            ("planted.py", 13, "image_size"), ("planted.py", 14, "future_queries")]
    assert "planted.py:4: 'chunk' declared with a default: read it from WAMConfig" in _message(hits)
