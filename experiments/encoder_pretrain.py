"""``make encoder-pretrain``: tiny encoders pretrained by their families' objectives on one simulator video corpus.

1. The corpus (``python -m experiments.video_corpus``: randomized scenes and motions, plus the labeled probe split),
   unless ``<corpus>/manifest.json`` exists.
2. Per recipe ``configs/encoder_pretrain/<base>.yaml`` (default: all): ``vjepa-wam fit``, resumed from
   ``<out>/<base>/last.ckpt`` and bounded by its ``TimeBudget`` (``--minutes``); a finished run (budget spent or
   ``max_steps`` reached) is not run again.  Then the trained encoder is exported to ``<out>/<base>/<name>.safetensors``
   (``<name>`` = ``<base>_sim``).
3. Linear probes (``experiments.pretraining.probe``: each cube's cell, the gripper's position) of the export
   and of its random twin (the base entry: the seeded init the training started from), on both probe splits: the
   task as it looks (``plain``) and with the corpus's randomized look (``varied``).
4. With ``--ship``, an export whose probe beats its twin's (averaged over the two splits, a higher cell accuracy
   and a lower gripper error: the plain split is nearly saturated by random features, the varied one close to
   chance, so neither alone separates them) is copied with its recipe into ``vjepa_wam/encoders/weights/``: the
   registry then lists ``<name>`` as ``"pretrained": true`` (``vjepa_wam.encoders.pretrained``).

Results go to ``benchmarks/results/encoder_pretraining.json`` (one row per encoder, rewritten after each).  Torch
runs ``--threads`` intra-op threads (1 by default: on a shared 2-core machine two threads are slower).

    python -m experiments.encoder_pretrain [--encoders vjepa2_1_tiny_p16 ...] [--minutes 15] [--ship]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from experiments.demo import REPO, _bin, run
from vjepa_wam.core.io import atomic_path, write_json_atomic

CONFIGS = REPO / "configs" / "encoder_pretrain"
RESULTS = REPO / "benchmarks" / "results" / "encoder_pretraining.json"
SUFFIX = "_sim"
PROBE_SPLITS = {"plain": "probe", "varied": "probe_varied"}  # name in the results -> corpus split


def recipes() -> dict[str, Path]:
    """Base encoder name -> its pretraining config."""
    return {p.stem: p for p in sorted(CONFIGS.glob("*.yaml"))}


def _state(checkpoint: Path) -> dict[str, Any]:
    """Steps and budgeted seconds of a TimeBudget checkpoint."""
    import torch

    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    budget = ckpt.get("callbacks", {}).get("TimeBudget", {})
    return {"steps": int(ckpt["global_step"]), "train_seconds": round(float(budget.get("elapsed", 0.0)), 1)}


def train(base: str, config: Path, out: Path, seconds: float, threads: int, log: list[dict]) -> Path:
    """Fits (or resumes) one recipe until its budget or ``max_steps``; returns ``last.ckpt``."""
    cfg = yaml.safe_load(config.read_text())
    run_dir, max_steps = out / base, int(cfg["trainer"]["max_steps"])
    last = run_dir / "last.ckpt"
    if last.is_file():
        state = _state(last)
        if state["steps"] >= max_steps or state["train_seconds"] >= seconds:
            print(f"[encoder-pretrain] {base}: finished ({state}), not run again", flush=True)
            return last
    cmd = [
        _bin("vjepa-wam"),
        "fit",
        "--config",
        str(config),
        f"--trainer.callbacks.seconds={seconds}",
        f"--trainer.callbacks.dirpath={run_dir}",
        "--trainer.logger.init_args.save_dir",
        str(out / "runs"),
        "--data.init_args.root",
        str(out / "corpus"),
    ]
    if last.is_file():
        cmd += ["--ckpt_path", str(last)]
    os.environ["OMP_NUM_THREADS"] = str(threads)
    run(cmd, log)
    if not last.is_file():
        raise FileNotFoundError(f"{base}: training wrote no {last}")
    return last


def export(base: str, checkpoint: Path) -> tuple[Any, Path, str]:
    """The trained encoder, renamed ``<base>_sim``, written next to its checkpoint; returns (encoder, path, sha256)."""
    from vjepa_wam.encoders.pretrained import save_weights
    from experiments.pretraining.module import EncoderPretraining

    encoder = EncoderPretraining.exported_encoder(checkpoint)
    encoder.name = base + SUFFIX
    path = checkpoint.parent / f"{encoder.name}.safetensors"
    return encoder, path, save_weights(encoder, path)


def split_mean(probe: dict[str, dict[str, float]], metric: str) -> float:
    return sum(probe[split][metric] for split in PROBE_SPLITS) / len(PROBE_SPLITS)


def beats(probe: dict[str, dict[str, float]], twin: dict[str, dict[str, float]]) -> bool:
    """The shipping rule: averaged over the probe splits, a higher cell accuracy and a lower gripper error."""
    return split_mean(probe, "cell_accuracy") > split_mean(twin, "cell_accuracy") and split_mean(
        probe, "gripper_rmse_cm"
    ) < split_mean(twin, "gripper_rmse_cm")


def recipe_of(base: str, config: Path, checkpoint: Path, sha256: str, row: dict[str, Any], corpus: Path) -> dict:
    cfg = yaml.safe_load(config.read_text())
    manifest = json.loads((corpus / "manifest.json").read_text())
    return {
        "name": base + SUFFIX,
        "base": base,
        "objective": cfg["model"]["init_args"]["objective"],
        "options": cfg["model"]["init_args"].get("options") or {},
        "config": str(config.relative_to(REPO)),
        "model": {k: v for k, v in cfg["model"]["init_args"].items() if k not in ("objective", "options")},
        "data": cfg["data"]["init_args"],
        "max_steps": cfg["trainer"]["max_steps"],
        "corpus": {
            "episodes": sum(s["episodes"] for s in manifest["corpus"]),
            "date": manifest["date"],
            "shards": [s["sha256"] for s in manifest["corpus"]],
        },
        **{k: row[k] for k in ("steps", "train_seconds", "threads", "probe", "random_twin_probe")},
        "date": row["date"],
        "sha256": sha256,
    }


def probes(encoder: Any, splits: dict[str, list]) -> dict[str, dict[str, float]]:
    from experiments.pretraining.probe import linear_probe

    return {name: linear_probe(encoder, episodes) for name, episodes in splits.items()}


def pretrain_one(base: str, config: Path, args: argparse.Namespace, probe_episodes: dict, log: list[dict]) -> dict:
    from vjepa_wam.encoders import build_encoder
    from vjepa_wam.encoders.pretrained import WEIGHTS_DIR

    out = REPO / args.out
    checkpoint = train(base, config, out, args.minutes * 60, args.threads, log)
    encoder, weights, sha256 = export(base, checkpoint)
    row = {
        "encoder": base + SUFFIX,
        "base": base,
        **_state(checkpoint),
        "threads": args.threads,
        "probe": probes(encoder, probe_episodes),
        "random_twin_probe": probes(build_encoder(base), probe_episodes),
        "date": time.strftime("%Y-%m-%d"),
        "weights_sha256": sha256,
    }
    row["beats_random_twin"] = beats(row["probe"], row["random_twin_probe"])
    row["shipped"] = bool(args.ship and row["beats_random_twin"])
    if row["shipped"]:
        WEIGHTS_DIR.mkdir(parents=True, exist_ok=True)
        with atomic_path(WEIGHTS_DIR / weights.name) as tmp:
            shutil.copyfile(weights, tmp)
        write_json_atomic(
            WEIGHTS_DIR / f"{base + SUFFIX}.json", recipe_of(base, config, checkpoint, sha256, row, out / "corpus")
        )
    return row


def main(argv: Sequence[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(prog="python -m experiments.encoder_pretrain", description=__doc__.split("\n")[0])
    ap.add_argument("--encoders", nargs="*", default=None, help=f"base encoders (default: all of {CONFIGS.name}/)")
    ap.add_argument("--minutes", type=float, default=15.0, help="training wall-time budget per encoder")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads of the training runs")
    ap.add_argument("--out", default="results/pretrain", help="corpus, runs, checkpoints and exports")
    ap.add_argument("--corpus-episodes", type=int, default=120, help="randomized corpus episodes (when generated)")
    ap.add_argument("--ship", action="store_true", help="copy exports that beat their twins into the package")
    ap.add_argument("--results", default=str(RESULTS.relative_to(REPO)), help="probe results JSON")
    args = ap.parse_args(argv)
    available = recipes()
    unknown = sorted(set(args.encoders or []) - set(available))
    if unknown:
        raise ValueError(f"no pretraining recipe for {unknown}; recipes: {sorted(available)} ({CONFIGS})")
    corpus, log = REPO / args.out / "corpus", []
    if not (corpus / "manifest.json").is_file():
        run(
            [
                sys.executable,
                "-m",
                "experiments.video_corpus",
                "--out",
                str(corpus),
                "--episodes",
                str(args.corpus_episodes),
            ],
            log,
        )
    from experiments.pretraining.corpus import load_split

    probe_episodes = {name: load_split(corpus, split) for name, split in PROBE_SPLITS.items()}
    results = REPO / args.results
    rows = {r["encoder"]: r for r in (json.loads(results.read_text())["rows"] if results.is_file() else [])}
    for base in args.encoders or list(available):
        row = pretrain_one(base, available[base], args, probe_episodes, log)
        rows[row["encoder"]] = row
        write_json_atomic(
            results, {"machine": "2-core CPU (shared)", "rows": sorted(rows.values(), key=lambda r: r["encoder"])}
        )
        mine, twin = row["probe"], row["random_twin_probe"]
        print(
            f"[encoder-pretrain] {row['encoder']} (probes, mean of the splits): "
            f"{split_mean(mine, 'cell_accuracy'):.3f} cells, {split_mean(mine, 'gripper_rmse_cm'):.2f} cm; random twin "
            f"{split_mean(twin, 'cell_accuracy'):.3f}, {split_mean(twin, 'gripper_rmse_cm'):.2f} cm; "
            f"shipped {row['shipped']}",
            flush=True,
        )
    return list(rows.values())


if __name__ == "__main__":
    try:
        main()
    except ValueError as exc:
        sys.exit(f"python -m experiments.encoder_pretrain: error: {exc}")
