"""Matched sweeps of paper Sec. 5.3 (``make encoder-sweep``) and Table 9 (``make ablations``).

Same data, recipe, budget and seed for every row; only the swept value changes (the encoder registry name, or
an ablation config fragment).  Each run is its own set of processes (``vjepa-wam-prep latents``, ``vjepa-wam fit``,
``vjepa-wam validate``); a row is appended to the CSV as soon as its run finishes, so an interrupted sweep resumes
and a re-run skips finished rows.  The Markdown table is rewritten from the CSV after every row.

* ``--scale demo`` (default): the demo task of ``configs/demo.yaml`` on a CPU, the tiny variant of every
  registered encoder family.
* ``--scale paper``: ``configs/libero.yaml`` + ``configs/encoders/<name>.yaml`` with rollouts on LIBERO and
  LIBERO-Plus (needs the real weights under ``$VJEPA_WAM_WEIGHTS/<name>`` and GPUs).
* ``--scale cpu`` / ``quick``: the encoders pretrained here (default), three seeds (quick: one, shorter), in
  distribution and under the seven shift categories, with 95% intervals (``experiments.shift_sweep``;
  ``benchmarks/results/encoder_sweep_cpu.json``).

    python -m experiments.sweep encoders [--encoders a b ...] [--scale demo|paper|cpu|quick] [--max-steps N]
    python -m experiments.sweep ablations [--scale demo|paper]
"""

from __future__ import annotations

import argparse
import csv
import io
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from experiments.demo import ENCODER, REPO, eval_json, prepare_data, run, train_and_evaluate
from vjepa_wam.core.io import write_text_atomic

ABLATIONS = {"full": "Full model", "context_only": "Context-only", "no_future_loss": "Future queries, no future loss"}
ENCODER_COLUMNS = ["encoder", "family", "frozen_params_M", "latent_dim", "success_demo", "episodes",
                   "final_future_loss", "train_seconds"]
ABLATION_COLUMNS = ["configuration", "future_queries", "future_loss", "success_demo", "episodes",
                    "final_future_loss", "train_seconds"]


def read_rows(path: Path) -> list[dict]:
    return list(csv.DictReader(path.open())) if path.is_file() else []


def write_rows(path: Path, rows: list[dict], columns: list[str]) -> None:
    """Atomic rewrite of the whole CSV (temp file + rename): a crash never leaves a half row."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, buf.getvalue())


def write_markdown(path: Path, rows: list[dict], columns: list[str], title: str) -> None:
    measured = f"Measured {time.strftime('%Y-%m-%d')}; one row per run (same data, recipe, budget, seed)."
    lines = [f"# {title}", "", measured, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(str(r.get(c, "")) for c in columns) + " |" for r in rows]
    write_text_atomic(path, "\n".join(lines) + "\n")


def final_scalar(runs: Path, tag: str) -> float | None:
    """Last value of a TensorBoard scalar in the newest fit run under ``runs``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for event in sorted(runs.glob("*/version_*/events.out.tfevents.*"), key=lambda p: p.stat().st_mtime):
        acc = EventAccumulator(str(event), size_guidance={"scalars": 0})
        acc.Reload()
        if tag in acc.Tags()["scalars"]:
            return float(acc.Scalars(tag)[-1].value)
    return None


def demo_run(out: Path, data_root: Path, overrides: list[str], max_steps: int, eval_episodes: int,
             encoder: str) -> dict:
    """One matched demo-scale run: latents of ``encoder``, fit, validate with rollouts."""
    log: list[dict] = []
    prepare_data(data_root, data_root.parent / "raw", 200, log, encoder=encoder)
    overrides = [*overrides, "--trainer.log_every_n_steps", str(min(25, max_steps))]
    results = train_and_evaluate(data_root, out, log, overrides, max_steps, eval_episodes)
    summary = eval_json(results, 0.0)
    fit = [s for s in log if " fit " in s["cmd"]]
    return {
        "success_demo": round(summary["success_rate"], 3),
        "episodes": summary["episodes"],
        "final_future_loss": final_scalar(out / "runs", "train/loss_future"),
        "train_seconds": fit[-1]["seconds"] if fit else "",
    }


def paper_run(out: Path, fragments: list[str], encoder: str) -> dict:
    """One paper-scale run on LIBERO (+ LIBERO-Plus rollouts): the commands a GPU cluster job executes."""
    weights = os.environ.get("VJEPA_WAM_WEIGHTS")
    cfg = ["--config", str(REPO / "configs/libero.yaml")] + [a for f in fragments for a in ("--config", f)]
    if weights:
        cfg += ["--model.init_args.wam.encoder_weights", str(Path(weights) / encoder)]
    cfg += ["--trainer.logger.init_args.save_dir", str(out / "runs")]
    log: list[dict] = []
    run(["vjepa-wam", "fit", *cfg], log)
    ckpt = sorted((out / "runs").glob("*/version_*/checkpoints/last.ckpt"))[-1]
    row: dict = {
        "train_seconds": log[-1]["seconds"], "final_future_loss": final_scalar(out / "runs", "train/loss_future")
    }
    for suite in ("libero", "libero_plus"):
        run(["vjepa-wam", "validate", *cfg, "--ckpt_path", str(ckpt),
             "--trainer.callbacks+=vjepa_wam.callbacks.RolloutEvaluation", f"--trainer.callbacks.suite={suite}"], log)
        from vjepa_wam.sim.evaluate import read_results

        records = read_results(sorted((out / "runs").glob("*/version_*/rollouts/*/episodes.jsonl"))[-1])
        row[f"success_{suite}"] = round(sum(r["success"] for r in records) / max(1, len(records)), 4)
    return row


def sweep_encoders(args: argparse.Namespace) -> list[dict]:
    from vjepa_wam.encoders import build_encoder, encoder_entry, tiny_encoders
    from vjepa_wam.encoders.registry import parameter_count

    if args.scale in ("cpu", "quick"):
        from experiments import shift_sweep

        return shift_sweep.main(args)["rows"]
    names = args.encoders or tiny_encoders()
    columns = ENCODER_COLUMNS if args.scale == "demo" else [c for c in ENCODER_COLUMNS if c != "success_demo"] + [
        "success_libero", "success_libero_plus"]
    out = REPO / args.out
    csv_path, rows = out / "encoder_sweep.csv", read_rows(out / "encoder_sweep.csv")
    for name in names:
        if any(r["encoder"] == name for r in rows):
            print(f"[sweep] {name}: done, skipped")
            continue
        entry = encoder_entry(name)
        row = {"encoder": name, "family": entry.family, "latent_dim": entry.contract.dim,
               "frozen_params_M": round(parameter_count(build_encoder(name, device="meta")) / 1e6, 3)}
        run_dir = out / "encoder_sweep" / name
        if args.scale == "demo":
            overrides = ["--model.init_args.wam.encoder", name]
            row.update(demo_run(run_dir, REPO / args.data, overrides, args.max_steps, args.eval_episodes, name))
        else:
            row.update(paper_run(run_dir, [str(REPO / f"configs/encoders/{name}.yaml")], name))
        rows.append(row)
        write_rows(csv_path, rows, columns)
        write_markdown(out / "encoder_sweep.md", rows, columns, "Visual-foundation comparison (paper Table 4 layout)")
    return rows


def sweep_ablations(args: argparse.Namespace) -> list[dict]:
    out = REPO / args.out
    csv_path, rows = out / "ablations.csv", read_rows(out / "ablations.csv")
    for key, label in ABLATIONS.items():
        if any(r["configuration"] == label for r in rows):
            print(f"[ablations] {label}: done, skipped")
            continue
        fragment = str(REPO / f"configs/ablations/{key}.yaml")
        row = {"configuration": label, "future_queries": key != "context_only", "future_loss": key == "full"}
        if args.scale == "demo":
            row.update(demo_run(out / "ablations" / key, REPO / args.data, ["--config", fragment], args.max_steps,
                                args.eval_episodes, ENCODER))
        else:
            row.update(paper_run(out / "ablations" / key, [fragment], "vjepa2_1_vitl16"))
        rows.append(row)
        write_rows(csv_path, rows, ABLATION_COLUMNS)
        title = "Future-prediction controls (paper Table 9 layout)"
        write_markdown(out / "ablations.md", rows, ABLATION_COLUMNS, title)
    return rows


def main(argv: Sequence[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(prog="python -m experiments.sweep", description=__doc__.split("\n")[0])
    ap.add_argument("kind", choices=["encoders", "ablations"], help="what to sweep")
    ap.add_argument("--encoders", nargs="*", default=None, help="registry names (default: one tiny per family)")
    ap.add_argument("--scale", choices=["demo", "paper", "cpu", "quick"], default="demo",
                    help="demo task on CPU (one seed), LIBERO, or the seeded demo sweep with shifts (cpu, quick)")
    ap.add_argument("--out", default="results", help="where the CSV / Markdown tables and runs go")
    ap.add_argument("--data", default="results/demo/data", help="demo dataset root (demo scale)")
    ap.add_argument("--max-steps", type=int, default=300, help="training steps per run (demo scale)")
    ap.add_argument("--eval-episodes", type=int, default=5, help="rollouts per instruction (demo scale)")
    ap.add_argument("--results", default=None, help="cpu/quick scale: the JSON (default benchmarks/results/...)")
    ap.add_argument("--workers", type=int, default=1,
                    help="cpu/quick scale: sweep processes sharing the runs (each with cores / workers threads)")
    args = ap.parse_args(argv)
    return sweep_encoders(args) if args.kind == "encoders" else sweep_ablations(args)


if __name__ == "__main__":
    try:
        main()
    except ValueError as exc:  # a bad input (stale demonstrations, an unknown encoder): one line, no traceback
        sys.exit(f"python -m experiments.sweep: error: {exc}")
