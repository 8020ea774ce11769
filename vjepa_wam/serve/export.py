"""``vjepa-wam export``: a trained policy as a folder the Hugging Face Hub accepts, no pickle inside.

    model.safetensors   the world-action model's weights (the frozen encoders are rebuilt from their names)
    config.json         ``PolicyConfig``: model sizes, encoder identity and contract key, views, normalization
                        statistics, dimensions, chunk, past-frame offset
    README.md           a model card: what the policy reads and returns, its training, its evaluation figures

``WAMPolicy.from_pretrained(DIR)`` loads it strictly; ``vjepa-wam serve --model DIR`` serves it.

    vjepa-wam export --ckpt_path last.ckpt --out exported/ [--config C ...] [--eval-json results/demo/eval.json]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from vjepa_wam.io import atomic_path, write_json_atomic, write_text_atomic
from vjepa_wam.serve.config import PolicyConfig, check_run_config, read_checkpoint, read_config

WEIGHTS, CONFIG, CARD = "model.safetensors", "config.json", "README.md"


def model_card(config: PolicyConfig, parameters: int, run: dict | None, evaluation: dict | None) -> str:
    """The README.md of an export (YAML front matter for the Hub, then the card)."""
    data = ((run or {}).get("data") or {})
    data_line = (f"`{data.get('class_path', '?')}` with `{json.dumps(data.get('init_args', {}), sort_keys=True)}`"
                 if data else "not recorded (export with the run's `--config` to name it)")
    train = config.training
    lines = [
        "---", "library_name: vjepa_wam", "license: mit", "pipeline_tag: robotics",
        "tags: [robotics, world-action-model, v-jepa, flow-matching, openpi]", "---", "",
        "# V-JEPA Policy world-action model", "",
        f"A future-latent predictor and a flow-matching action expert ({parameters / 1e6:.2f} M parameters) on the "
        f"frozen `{config.encoder}` encoder and the `{config.text_encoder}` text encoder (rebuilt from their registry "
        "names; not stored here).", "",
        "## Inputs and outputs", "",
        "| | |", "|---|---|",
        f"| views | {', '.join(config.views)} (uint8 RGB, resized to {config.encoder_contract().resolution} px) |",
        f"| frames per view | the current one and the one {config.past_offset} control steps earlier |",
        f"| state | {config.state_dim} values, raw (normalized inside, `{config.normalizer['mode']}`) |",
        f"| actions | a chunk of {config.chunk} x {config.action_dim}, raw (denormalized) |",
        f"| sampler | {config.euler_steps} Euler steps of the flow |", "",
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


def export(ckpt_path: str | Path, out: str | Path, eval_json: str | Path | None = None,
           run_config: dict | None = None, config_source: str = "--config") -> Path:
    """Write the export of ``ckpt_path`` into ``out`` (each file atomically); returns ``out``."""
    from safetensors.torch import save_file

    config, state = read_checkpoint(ckpt_path)
    if run_config is not None:
        config = check_run_config(config, run_config, config_source)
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
    with atomic_path(out / WEIGHTS) as tmp:
        save_file(tensors, str(tmp), metadata={"format": "pt"})
    write_json_atomic(out / CONFIG, config.to_dict(), indent=2, sort_keys=False)
    write_text_atomic(out / CARD, model_card(config, sum(t.numel() for t in tensors.values()), run_config, evaluation))
    return out


def read_export(directory: str | Path) -> tuple[PolicyConfig, dict[str, torch.Tensor]]:
    """(config, model state dict) of an exported folder."""
    from safetensors.torch import load_file

    directory = Path(directory)
    for name in (CONFIG, WEIGHTS):
        if not (directory / name).is_file():
            raise FileNotFoundError(f"{directory / name} not found: is {directory} a `vjepa-wam export` folder?")
    return read_config(directory / CONFIG), load_file(str(directory / WEIGHTS))


def main(argv: Sequence[str] | None = None, run_config: dict[str, Any] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="vjepa-wam export", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt_path", required=True, help="world-action training checkpoint")
    ap.add_argument("--out", required=True, help="output folder (model.safetensors, config.json, README.md)")
    ap.add_argument("--config", action="append", default=[],
                    help="the run's YAML config(s): checked against the checkpoint, its data named in the card")
    ap.add_argument("--eval-json", default=None, help="an evaluation summary (results/demo/eval.json) for the card")
    args = ap.parse_args(argv)
    out = export(args.ckpt_path, args.out, args.eval_json, run_config, " ".join(args.config))
    print(f"exported {args.ckpt_path} -> {out} ({', '.join(sorted(p.name for p in out.iterdir()))})")
