"""``make demo``: the embedded default end to end, with the project's own commands.

1. scripted-expert demonstrations in the demo task (``python -m experiments.demo_gen``, original LIBERO HDF5 layout);
2. ``vjepa-wam-prep libero-hdf5`` -> shards, ``stats``, ``text --text-encoder minilm_l6``, ``latents`` of the frozen
   tiny V-JEPA 2.1-architecture encoder (``vjepa2_1_tiny_p16``: 16 px patches, 4 x 4 tokens per frame);
3. ``vjepa-wam fit --config configs/demo.yaml``;
4. ``vjepa-wam validate --ckpt_path last.ckpt`` runs the rollout callback; the success rate is printed and written to
   ``results/demo/eval.json`` (``success_rate``, ``episodes``, ``per_instruction``, ``seconds``).

Every stage is skipped when its output exists (re-running resumes); demonstrations recorded under another task
layout (``vjepa_wam.sim.demo.task_layout`` in ``demo_gen.json``) are refused with an error that names what differs.
``--blind`` trains and evaluates the same recipe with every visual latent zeroed (``make demo-blind``; results in
``results/demo_blind``).  ``--shift`` evaluates the (trained, or trained first) checkpoint on the ``demo_shift`` suite
instead (``make demo-shift``): the unshifted episodes and the same scenes under LIBERO-Plus's seven categories of
distribution shift at three levels (``vjepa_wam.sim.shift``; 4 episodes per instruction and level by default), written
to ``eval_shift.json`` with a ``shift`` table (per category and level, pooled, next to the unshifted rate).

    python -m experiments.demo [--blind] [--shift] [--episodes 450] [--max-steps 2800] [--eval-episodes 24]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from vjepa_wam.cli import wam_of_configs
from vjepa_wam.core.io import write_json_atomic

REPO = Path(__file__).resolve().parents[1]
DEMO_CONFIG = REPO / "configs" / "demo.yaml"
WAM = wam_of_configs([DEMO_CONFIG])  # the model's settings, read from configs/demo.yaml (declared there only)
ENCODER = WAM.encoder
CLIP_OFFSETS = ("-4", "0", "4", "8", "12", "16")
EPISODES = 450  # expert demonstrations: 225 scenes, each with both instructions
EXPERT_NOISE = "0.3"  # DART-style perturbation of the executed actions (the labels stay the expert's)
SHIFT_EPISODES = 4  # demo_shift episodes per instruction and level: 24 per category, 24 unshifted


def _bin(name: str) -> str:
    """A console script of this environment (falls back to ``python -m``)."""
    path = Path(sys.executable).parent / name
    return str(path) if path.exists() else name


def run(cmd: Sequence[str], log: list[dict]) -> None:
    """Run one pipeline command, echoing it, and record its wall time."""
    print("+", " ".join(cmd), flush=True)
    start = time.monotonic()
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
    # the checkout on the import path: configs of the studies name classes of experiments/, which is not installed
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    subprocess.run(list(cmd), check=True, cwd=REPO, env=env)
    log.append({"cmd": " ".join(cmd), "seconds": round(time.monotonic() - start, 1)})


def prepare_data(data_root: Path, raw: Path, episodes: int, log: list[dict], encoder: str = ENCODER,
                 image_size: int | None = None) -> None:
    """Demonstrations -> shards -> stats -> text -> latents of ``encoder`` (each step only when missing).

    Demonstrations recorded under another task layout (``vjepa_wam.sim.demo.task_layout``: an older checkout,
    an edited task) are refused with an error naming what differs: they are never reused silently.
    """
    if (raw / "demo_gen.json").is_file():
        check_task_layout(raw / "demo_gen.json", data_root)
    else:
        run([sys.executable, "-m", "experiments.demo_gen", "--out", str(raw), "--episodes", str(episodes),
             "--workers", "2", "--noise", EXPERT_NOISE], log)
    wanted = {"encoder": encoder} | ({} if image_size is None else {"image_size": image_size})
    wam = {k: v for k, v in wanted.items() if getattr(WAM, k) != v}  # only what differs from configs/demo.yaml
    convert_and_encode(data_root, raw, log, ("agentview_rgb",), CLIP_OFFSETS, wam=wam)


def convert_and_encode(data_root: Path, raw: Path, log: list[dict], views: Sequence[str], clip_offsets: Sequence[str],
                       configs: Sequence[Path] = (DEMO_CONFIG,), wam: Mapping[str, Any] | None = None) -> None:
    """LIBERO-layout HDF5 files under ``raw`` (observation keys ``views``) -> ``libero-hdf5`` shards -> ``stats`` ->
    ``text`` -> ``latents`` (each step only when its output is missing; latents resume shard by shard).  The text
    encoder and the latents follow the model of the training ``configs`` (``wam``: fields set over them, the
    overrides a run gives ``vjepa-wam fit`` as ``--model.init_args.wam.*``)."""
    prep = _bin("vjepa-wam-prep")
    with tempfile.TemporaryDirectory() as tmp:
        configs = [*configs]
        if wam:
            fragment = Path(tmp) / "wam.yaml"
            fragment.write_text(yaml.safe_dump({"model": {"init_args": {"wam": dict(wam)}}}))
            configs.append(fragment)
        text_encoder = wam_of_configs(configs).text_encoder
        if not (data_root / "manifest.json").is_file():
            run([prep, "libero-hdf5", "--src", str(raw), "--out", str(data_root), "--views", *views], log)
        if not (data_root / "stats.json").is_file():
            run([prep, "stats", "--root", str(data_root)], log)
        if not (data_root / "text" / text_encoder).is_dir():
            run([prep, "text", "--root", str(data_root), "--text-encoder", text_encoder], log)
        latents = [prep, "latents", "--root", str(data_root), *[a for c in configs for a in ("--config", str(c))],
                   "--clip-offsets", *clip_offsets, "--device", "cpu", "--batch-size", "64"]
        run(latents, log)  # resumable: finished latent shards are kept


def check_task_layout(summary_path: Path, data_root: Path) -> None:
    """Raises ValueError when the demonstrations of ``summary_path`` (``demo_gen.json``) are of another layout."""
    from vjepa_wam.sim.demo import task_layout

    recorded = json.loads(summary_path.read_text()).get("task")
    current = task_layout()
    if recorded == current:
        return
    if recorded is None:
        what = "no task layout recorded: written by an older version"
    else:
        keys = sorted(k for k in {*recorded, *current} if recorded.get(k) != current.get(k))
        what = "; ".join(f"{k}: recorded {recorded.get(k)!r}, current {current.get(k)!r}" for k in keys)
    raise ValueError(f"{summary_path}: the demonstrations there are of another demo task layout ({what}). "
                     f"Delete {summary_path.parent} and {data_root} to regenerate them.")


def train_and_evaluate(data_root: Path, out: Path, log: list[dict], overrides: Sequence[str] = (),
                       max_steps: int | None = None, eval_episodes: int | None = None,
                       suite: str | None = None, configs: Sequence[Path] = (DEMO_CONFIG,),
                       validate: Sequence[str] = ()) -> dict:
    """``vjepa-wam fit`` then ``vjepa-wam validate`` with rollouts (on ``suite``, default the config's); returns the
    per-episode records of validate.  ``configs`` are composed in order (the last one's ``trainer.max_steps`` is
    the target unless ``max_steps`` is given); ``validate`` are extra arguments of validate only."""
    cli = _bin("vjepa-wam")
    runs = out / "runs"
    common = [a for c in configs for a in ("--config", str(c))] + ["--data.init_args.root", str(data_root),
              "--trainer.logger.init_args.save_dir", str(runs), *overrides]
    if eval_episodes is not None:
        common += [f"--trainer.callbacks.episodes_per_task={eval_episodes}"]
    evaluate = [f"--trainer.callbacks.suite={suite}"] if suite else []
    ckpt = _last_checkpoint(runs)
    steps = [yaml.safe_load(Path(c).read_text()).get("trainer", {}).get("max_steps") for c in configs]
    target = max_steps if max_steps is not None else [s for s in steps if s is not None][-1]
    if ckpt is None or _checkpoint_step(ckpt) < target:  # none yet, or an interrupted fit's epoch-end checkpoint
        extra = [] if max_steps is None else ["--trainer.max_steps", str(max_steps)]
        run([cli, "fit", *common, *extra, *([] if ckpt is None else ["--ckpt_path", str(ckpt)])], log)
        ckpt = _last_checkpoint(runs)
    if ckpt is None:
        raise FileNotFoundError(f"training wrote no checkpoint under {runs}")
    run([cli, "validate", *common, *evaluate, *validate, "--ckpt_path", str(ckpt)], log)
    results = sorted(runs.glob("*/version_*/rollouts/*/episodes.jsonl"), key=lambda p: p.stat().st_mtime)
    if not results:
        raise FileNotFoundError(f"validate wrote no rollout results under {runs}")
    from vjepa_wam.sim.evaluate import read_results

    return {"records": read_results(results[-1]), "directory": str(results[-1].parent)}


def _checkpoint_step(ckpt: Path) -> int:
    import torch

    return int(torch.load(ckpt, map_location="cpu", weights_only=False)["global_step"])


def _last_checkpoint(runs: Path) -> Path | None:
    found = sorted(runs.glob("*/version_*/checkpoints/last.ckpt"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def eval_json(results: dict, seconds: float) -> dict:
    """The demo's summary: success rate, episode count and success per instruction of the unshifted episodes, wall
    time; with shifted episodes also ``shift`` (``vjepa_wam.sim.shift.shift_tables``: unshifted, per category and level,
    pooled)."""
    from vjepa_wam.sim.shift import shift_tables

    records = results["records"]
    unshifted = [r for r in records if not r.get("category")]
    per_instruction: dict[str, list[bool]] = {}
    for r in unshifted:
        per_instruction.setdefault(r.get("instruction") or r["task"], []).append(bool(r["success"]))
    summary = {
        "success_rate": sum(bool(r["success"]) for r in unshifted) / max(1, len(unshifted)),
        "episodes": len(unshifted),
        "per_instruction": {k: sum(v) / len(v) for k, v in sorted(per_instruction.items())},
        "seconds": round(seconds, 1),
        "rollouts": results["directory"],
    }
    if shift := shift_tables(records):
        summary["shift"] = shift
    return summary


def main(argv: Sequence[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m experiments.demo", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="output folder (default results/demo, results/demo_blind)")
    ap.add_argument("--data", default="results/demo/data", help="converted dataset root (shared with --blind)")
    ap.add_argument("--episodes", type=int, default=EPISODES, help="expert demonstrations to generate")
    ap.add_argument("--max-steps", type=int, default=None, help="training steps (default: configs/demo.yaml)")
    ap.add_argument("--eval-episodes", type=int, default=None, help="rollouts per instruction (default: config)")
    ap.add_argument("--blind", action="store_true", help="the blind control: every visual latent zeroed")
    ap.add_argument("--shift", action="store_true", help="evaluate on the demo_shift suite (eval_shift.json)")
    ap.add_argument("--fresh", action="store_true", help="delete the previous run of this output folder first")
    args = ap.parse_args(argv)
    out = REPO / (args.out or ("results/demo_blind" if args.blind else "results/demo"))
    data_root = REPO / args.data
    if args.fresh and (out / "runs").exists():
        shutil.rmtree(out / "runs")
    start, log = time.monotonic(), []
    prepare_data(data_root, data_root.parent / "raw", args.episodes, log)
    overrides = ["--model.init_args.wam.blind", "true"] if args.blind else []
    eval_episodes = args.eval_episodes if args.eval_episodes is not None or not args.shift else SHIFT_EPISODES
    results = train_and_evaluate(data_root, out, log, overrides, args.max_steps, eval_episodes,
                                 "demo_shift" if args.shift else None)
    summary = {**eval_json(results, time.monotonic() - start), "blind": args.blind, "steps": log,
               "date": time.strftime("%Y-%m-%d")}
    out.mkdir(parents=True, exist_ok=True)
    path = out / ("eval_shift.json" if args.shift else "eval.json")
    write_json_atomic(path, summary)
    print(f"success_rate {summary['success_rate']:.2f} over {summary['episodes']} episodes "
          f"({summary['per_instruction']}) in {summary['seconds']:.0f} s -> {path}")
    if "shift" in summary:
        shift = summary["shift"]
        unshifted, shifted = shift["in_distribution"]["success_rate"], shift["shifted"]["success_rate"]
        print(f"unshifted {unshifted:.2f}, shifted {shifted:.2f}: "
              + ", ".join(f"{c} {r['success_rate']:.2f}" for c, r in shift["per_category"].items()))
    return summary


if __name__ == "__main__":
    try:
        main()
    except ValueError as exc:  # a bad input (stale demonstrations, a bad flag value): one line, no traceback
        sys.exit(f"python -m experiments.demo: error: {exc}")
