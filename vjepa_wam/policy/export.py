"""``vjepa-wam export``: a trained policy as a folder the Hugging Face Hub accepts, no pickle inside.

    model.safetensors   the world-action model's weights
    config.json         ``PolicyConfig``: model sizes, encoder identity and contract key, views, normalization
                        statistics, dimensions, chunk, past-frame offset, embodiment; paths relative to the folder
    encoder/            the frozen encoder's weights (when it has any: the tiny variants are a seeded init)
    text_encoder/       the text encoder's weights when they are a local path (else its registry name and hub id)
    README.md           a model card: what the policy reads and returns, its training, its evaluation figures
    manifest.json       the sha256 of every other file: checked at load, a changed or missing file is refused by name

The folder is self-contained: copied to a robot machine, it serves without the run that trained it.
``WAMPolicy.from_pretrained(DIR)`` loads it strictly; ``vjepa-wam serve --model DIR`` serves it.

    vjepa-wam export --ckpt_path last.ckpt --out exported/ [--config C ...] [--eval-json results/demo/eval.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from vjepa_wam.core.io import atomic_path, sha256_file, write_json_atomic, write_text_atomic
from vjepa_wam.policy.policy_config import (
    PolicyConfig,
    add_embodiment_arguments,
    check_run_config,
    read_checkpoint,
    read_config,
    with_embodiment,
)

WEIGHTS, CONFIG, CARD, MANIFEST = "model.safetensors", "config.json", "README.md", "manifest.json"
MANIFEST_FORMAT = "vjepa_wam.manifest/1"
ENCODER_DIR, TEXT_DIR = "encoder", "text_encoder"


def model_card(config: PolicyConfig, parameters: int, run: dict | None, evaluation: dict | None) -> str:
    """The README.md of an export (YAML front matter for the Hub, then the card)."""
    data = ((run or {}).get("data") or {})
    data_line = (f"`{data.get('class_path', '?')}` with `{json.dumps(data.get('init_args', {}), sort_keys=True)}`"
                 if data else "not recorded (export with the run's `--config` to name it)")
    train, m = config.training, config.model
    lines = [
        "---", "library_name: vjepa_wam", "license: mit", "pipeline_tag: robotics",
        "tags: [robotics, world-action-model, v-jepa, flow-matching, openpi]", "---", "",
        "# V-JEPA Policy world-action model", "",
        f"A future-latent predictor and a flow-matching action expert ({parameters / 1e6:.2f} M parameters) on the "
        f"frozen `{m.encoder}` encoder and the `{m.text_encoder}` text encoder (rebuilt from their registry "
        "names; their weights, when they have local ones, are in `encoder/` and `text_encoder/`; `manifest.json` "
        "holds the sha256 of every file).", "",
        "## Inputs and outputs", "",
        "| | |", "|---|---|",
        f"| views | {', '.join(m.views)} (uint8 RGB, resized to {config.encoder_contract().resolution} px) |",
        f"| frames per view | the current one and the one {config.past_offset} control steps earlier |",
        f"| state | {m.state_dim} values, raw (normalized inside, `{config.normalizer['mode']}`) |",
        f"| actions | a chunk of {m.chunk} x {m.action_dim}, raw (denormalized) |",
        f"| sampler | {m.euler_steps} Euler steps of the flow |", "",
        "## Training", "",
        f"Stage `{train.get('stage', '?')}`, {train.get('global_step', '?')} optimizer steps "
        f"(epoch {train.get('epoch', '?')}). Data: {data_line}.", "",
        "## Evaluation", "",
    ]  # fmt: skip
    if evaluation:
        lines += [f"Success rate **{evaluation['success_rate']:.3f}** over {evaluation['episodes']} closed-loop "
                  f"episodes ({evaluation.get('date', 'date not recorded')}).", ""]
        lines += ["| instruction | success |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in sorted((evaluation.get("per_instruction") or {}).items())]
        lines.append("")
    else:
        lines += ["No evaluation given (export with `--eval-json`).", ""]
    lines += [
        "## Use", "", "```python", "from vjepa_wam.policy import WAMPolicy", "",
        "policy = WAMPolicy.from_pretrained(\"<this folder>\")  # policy.act(requests) -> raw action chunks", "```",
        "", "or serve it over openpi's websocket protocol: `vjepa-wam serve --model <this folder>`.", "",
    ]  # fmt: skip
    return "\n".join(lines)


def _readable(path: Path) -> None:
    """rw-r--r-- under the usual umask (a temporary file is created 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def _bundle(source: str | None, out: Path, folder: str) -> str | None:
    """Copy a local weights file or folder into ``out/folder``; returns the path relative to ``out`` (a hub id or
    None is returned as it is: nothing local to copy)."""
    if source is None or not Path(source).exists():
        return source
    src, target = Path(source), out / folder / Path(source).name
    target.parent.mkdir(parents=True, exist_ok=True)
    if src.is_dir():
        staging = target.with_name(f"{target.name}.{os.getpid()}.tmp")
        shutil.copytree(src, staging, dirs_exist_ok=True)
        shutil.rmtree(target, ignore_errors=True)
        os.replace(staging, target)
    else:
        with atomic_path(target) as tmp:
            shutil.copyfile(src, tmp)
        _readable(target)
    return target.relative_to(out).as_posix()


def write_manifest(directory: str | Path) -> Path:
    """``manifest.json``: the sha256 of every file of the folder (but itself), written last."""
    directory = Path(directory)
    files = sorted(p for p in directory.rglob("*")
                   if p.is_file() and p.name != MANIFEST and not p.name.endswith(".tmp"))
    manifest = {"format": MANIFEST_FORMAT,
                "files": {p.relative_to(directory).as_posix(): sha256_file(p) for p in files}}
    write_json_atomic(directory / MANIFEST, manifest)
    _readable(directory / MANIFEST)
    return directory / MANIFEST


def verify_manifest(directory: str | Path) -> str:
    """Every file ``manifest.json`` lists is there with its sha256; returns the manifest's own sha256 (the export's
    identity).  A missing manifest or file, or a changed one, is one ``ValueError`` naming it."""
    directory = Path(directory)
    path = directory / MANIFEST
    if not path.is_file():
        raise ValueError(f"{path} not found: {directory} is not a complete export (re-export it with vjepa-wam export)")
    try:
        manifest = json.loads(path.read_text())
        files = manifest["files"]
        assert manifest["format"] == MANIFEST_FORMAT and isinstance(files, dict)
    except (ValueError, KeyError, TypeError, AssertionError) as err:
        raise ValueError(f"{path} is not a {MANIFEST_FORMAT} manifest ({err}): the export was changed") from err
    for name in (CONFIG, WEIGHTS):
        if name not in files:
            raise ValueError(f"{path} does not list {name}: the export was changed")
    for name, digest in files.items():
        file = directory / name
        if not file.is_file():
            raise ValueError(f"{file} is missing from the export (listed in {MANIFEST})")
        if sha256_file(file) != digest:
            raise ValueError(f"{file} does not match its sha256 in {MANIFEST}: it (or {MANIFEST}) was changed since "
                             "export; restore it or re-export")
    return sha256_file(path)


def export(ckpt_path: str | Path, out: str | Path, eval_json: str | Path | None = None,
           run_config: dict | None = None, config_source: str = "--config", embodiment=None) -> Path:
    """Write the export of ``ckpt_path`` into ``out`` (each file atomically, the manifest last); returns ``out``.

    ``embodiment``: parsed ``--control-hz`` / ``--action-space`` / ``--gripper`` flags (see ``PolicyConfig``)."""
    from safetensors.torch import save_file

    from vjepa_wam.encoders import encoder_entry

    config, state = read_checkpoint(ckpt_path)
    if run_config is not None:
        config = check_run_config(config, run_config, config_source)
    if embodiment is not None:
        config = with_embodiment(config, embodiment)
    evaluation = None
    if eval_json is not None:
        if not Path(eval_json).is_file():
            raise FileNotFoundError(f"--eval-json: {eval_json} not found")
        evaluation = json.loads(Path(eval_json).read_text())
        if "success_rate" not in evaluation or "episodes" not in evaluation:
            raise ValueError(f"{eval_json}: expected an eval.json with 'success_rate' and 'episodes'")
    config.build_model().load_state_dict(state, strict=True)  # the weights fit the config before anything is written
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().clone() for k, v in state.items()}
    (out / MANIFEST).unlink(missing_ok=True)  # an export being rewritten is not a complete one
    encoder_weights = config.model.encoder_weights or encoder_entry(config.model.encoder).default_weights
    config = with_model_paths(config, _bundle(encoder_weights, out, ENCODER_DIR),
                              _bundle(config.model.text_encoder_path, out, TEXT_DIR))
    with atomic_path(out / WEIGHTS) as tmp:
        save_file(tensors, str(tmp), metadata={"format": "pt"})
    write_json_atomic(out / CONFIG, config.to_dict(), indent=2, sort_keys=False)
    write_text_atomic(out / CARD, model_card(config, sum(t.numel() for t in tensors.values()), run_config, evaluation))
    for name in (WEIGHTS, CONFIG, CARD):
        _readable(out / name)
    write_manifest(out)
    return out


def with_model_paths(config: PolicyConfig, encoder_weights: str | None, text_encoder_path: str | None) -> PolicyConfig:
    """``config`` whose model reads its encoder and text-encoder weights from these paths."""
    model = dataclasses.replace(config.model, encoder_weights=encoder_weights, text_encoder_path=text_encoder_path)
    return dataclasses.replace(config, model=model)


def _local(directory: Path, path: str | None) -> str | None:
    """A path of ``config.json`` (relative to the export) made absolute; a hub id or None as it is."""
    return str(directory / path) if path is not None and (directory / path).exists() else path


def read_export(directory: str | Path) -> tuple[PolicyConfig, dict[str, torch.Tensor]]:
    """(config, model state dict) of an exported folder, every file checked against its manifest first."""
    config, state, _ = read_export_with_identity(directory)
    return config, state


def read_export_with_identity(directory: str | Path) -> tuple[PolicyConfig, dict[str, torch.Tensor], str]:
    """(config, model state dict, the manifest's sha256) of an exported folder; the config's paths made absolute."""
    from safetensors.torch import load_file

    directory = Path(directory)
    for name in (CONFIG, WEIGHTS):
        if not (directory / name).is_file():
            raise FileNotFoundError(f"{directory / name} not found: is {directory} a `vjepa-wam export` folder?")
    identity = verify_manifest(directory)
    config = read_config(directory / CONFIG)
    config = with_model_paths(config, _local(directory, config.model.encoder_weights),
                              _local(directory, config.model.text_encoder_path))
    return config, load_file(str(directory / WEIGHTS)), identity


def main(argv: Sequence[str] | None = None, run_config: dict[str, Any] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="vjepa-wam export", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt_path", required=True, help="world-action training checkpoint")
    ap.add_argument("--out", required=True, help="output folder (model.safetensors, config.json, README.md)")
    ap.add_argument("--config", action="append", default=[],
                    help="the run's YAML config(s): checked against the checkpoint, its data named in the card")
    ap.add_argument("--eval-json", default=None, help="an evaluation summary (results/demo/eval.json) for the card")
    add_embodiment_arguments(ap)
    args = ap.parse_args(argv)
    out = export(args.ckpt_path, args.out, args.eval_json, run_config, " ".join(args.config), args)
    print(f"exported {args.ckpt_path} -> {out} ({', '.join(sorted(p.name for p in out.iterdir()))})")
