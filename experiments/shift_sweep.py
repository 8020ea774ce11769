"""The encoder comparison of paper Sec. 5.3 on a CPU: matched demo runs per encoder and seed, in distribution and
under every shift category, with 95% intervals (``make encoder-sweep``; ``SCALE=quick`` for one short seed).

Every (encoder, seed) run is the demo recipe (``configs/demo.yaml``: same demonstrations, steps, optimizer) with only
the frozen encoder and ``seed_everything`` changed: latents of that encoder, ``vjepa-wam fit``, then ``vjepa-wam
validate`` on the ``demo_shift`` suite (``vjepa_wam.sim.shift``: the unshifted episodes and the same scenes under
each of the seven categories).  A finished run leaves ``records.jsonl`` in its folder and is never run again; the
JSON (and its Markdown table) is rewritten after every run, so an interrupted sweep resumes and a partial one is
readable (``"complete": false``).

A cell (in distribution, a category, pooled shifted) reports the mean over seeds of the per-seed success rate and a
95% interval from a two-level bootstrap (seeds with replacement, then episodes within each drawn seed), so it holds
the spread across training seeds as well as the episode noise.  ``margins`` give, per encoder, the reference
encoder's (the first listed) success minus its own, in distribution and pooled under shift, with the same bootstrap.

Scales: ``cpu`` (seeds 7, 8, 9; 2,200 steps; 4 episodes per instruction and level: 24 per cell) and ``quick``
(seed 7; 300 steps; 1 per instruction and level: 6 per cell).
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vjepa_wam.core.io import write_json_atomic, write_text_atomic
from vjepa_wam.sim.shift import CATEGORIES

BOOTSTRAP = 2000


@dataclass(frozen=True)
class Scale:
    seeds: tuple[int, ...]
    max_steps: int
    episodes: int  # per instruction and shift level


SCALES = {"cpu": Scale((7, 8, 9), 2200, 4), "quick": Scale((7,), 300, 1)}


def cells(records: Sequence[Mapping[str, Any]]) -> dict[str, list[bool]]:
    """Success flags per cell: ``in_distribution``, each category, ``pooled`` (every shifted episode)."""
    out: dict[str, list[bool]] = {"in_distribution": [], "pooled": [], **{c: [] for c in CATEGORIES}}
    for record in records:
        category = record.get("category") or ""
        out[category or "in_distribution"].append(bool(record["success"]))
        if category:
            out["pooled"].append(bool(record["success"]))
    return out


def _resample(per_seed: Sequence[Sequence[bool]], rng: np.random.Generator) -> np.ndarray:
    """(BOOTSTRAP,) means over seeds (drawn with replacement) of per-seed rates of episodes drawn with replacement
    (a resampled rate of n flags with k successes is Binomial(n, k / n) / n)."""
    counts = np.asarray([len(f) for f in per_seed])
    rates = np.asarray([np.mean(f) for f in per_seed])
    drawn = rng.integers(len(per_seed), size=(BOOTSTRAP, len(per_seed)))
    return (rng.binomial(counts[drawn], rates[drawn]) / counts[drawn]).mean(axis=1)


def cell_summary(per_seed: Sequence[Sequence[bool]], rng: np.random.Generator) -> dict[str, Any]:
    """Mean of per-seed success rates, 95% bootstrap interval, per-seed rates and episode count."""
    per_seed = [list(f) for f in per_seed if len(f)]
    if not per_seed:
        return {"success": None, "ci95": None, "per_seed": [], "episodes": 0}
    draws = _resample(per_seed, rng)
    return {
        "success": float(np.mean([np.mean(f) for f in per_seed])),
        "ci95": [float(np.quantile(draws, 0.025)), float(np.quantile(draws, 0.975))],
        "per_seed": [float(np.mean(f)) for f in per_seed],
        "episodes": sum(len(f) for f in per_seed),
    }


def encoder_row(encoder: str, family: str, runs: Mapping[int, Sequence[Mapping[str, Any]]], seed: int = 0) -> dict:
    """One row of ``encoder_sweep_cpu.json`` from the records of each finished seed."""
    rng = np.random.default_rng(seed)
    by_seed = [cells(runs[s]) for s in sorted(runs)]
    summary = {name: cell_summary([c[name] for c in by_seed], rng) for name in by_seed[0]} if by_seed else {}
    return {
        "encoder": encoder,
        "family": family,
        "seeds": sorted(runs),
        "in_distribution": summary.get("in_distribution"),
        "shift": {c: summary.get(c) for c in CATEGORIES},
        "pooled": summary.get("pooled"),
    }


def margin(
    a: Mapping[int, Sequence[Mapping[str, Any]]],
    b: Mapping[int, Sequence[Mapping[str, Any]]],
    cell: str,
    rng: np.random.Generator,
) -> dict[str, Any]:
    """Success of ``b`` minus that of ``a`` in one cell, with an independent two-level bootstrap 95% interval."""
    flags = [[cells(runs[s])[cell] for s in sorted(runs)] for runs in (a, b)]
    if not all(any(len(f) for f in side) for side in flags):
        return {"difference": None, "ci95": None}
    draws = _resample(flags[1], rng) - _resample(flags[0], rng)
    observed = np.mean([np.mean(f) for f in flags[1]]) - np.mean([np.mean(f) for f in flags[0]])
    return {"difference": float(observed), "ci95": [float(np.quantile(draws, 0.025)), float(np.quantile(draws, 0.975))]}


def sweep_json(
    runs: Mapping[str, Mapping[int, Sequence[Mapping[str, Any]]]],
    families: Mapping[str, str],
    scale: str,
    expected_seeds: Sequence[int],
    meta: Mapping[str, Any],
) -> dict[str, Any]:
    """The whole result: rows, margins to the first encoder, completeness."""
    rows = [encoder_row(e, families[e], r) for e, r in runs.items() if r]
    reference = next(iter(runs), None)
    rng = np.random.default_rng(1)
    margins = {
        e: {
            "reference": reference,
            "in_distribution": margin(r, runs[reference], "in_distribution", rng),
            "pooled": margin(r, runs[reference], "pooled", rng),
        }
        for e, r in runs.items()
        if r and e != reference and runs[reference]
    }
    complete = all(sorted(r) == sorted(expected_seeds) for r in runs.values())
    return {"scale": scale, "complete": complete, **meta, "rows": rows, "margins": margins}


def _fmt(cell: Mapping[str, Any] | None) -> str:
    if not cell or cell.get("success") is None:
        return "-"
    lo, hi = cell["ci95"]
    return f"{100 * cell['success']:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def markdown(result: Mapping[str, Any]) -> str:
    """Table 4's layout: in distribution, each shift category, pooled; success % [95% interval]."""
    head = ["encoder", "family", "seeds", "in distribution", *CATEGORIES, "pooled shift"]
    title = (
        f"Encoder sweep ({result['scale']}, {'complete' if result['complete'] else 'partial'}; "
        f"{result.get('date', '')}, {result.get('machine', '')}): success % [95% bootstrap interval]."
    )
    lines = [title, "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in result["rows"]:
        values = [
            row["encoder"],
            row["family"],
            ",".join(map(str, row["seeds"])),
            _fmt(row["in_distribution"]),
            *(_fmt(row["shift"][c]) for c in CATEGORIES),
            _fmt(row["pooled"]),
        ]
        lines.append("| " + " | ".join(values) + " |")
    return "\n".join(lines) + "\n"


RunFn = Callable[[str, int, Scale, Path], list[dict]]


@contextmanager
def claimed(path: Path, wait: bool = False) -> Iterator[bool]:
    """An exclusive ``flock`` on ``path`` (created): yields whether it was taken.  The kernel drops it when the holder
    dies, so a killed worker never leaves a stale claim behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def finished_runs(encoders: Sequence[str], seeds: Sequence[int], out: Path) -> dict[str, dict[int, list[dict]]]:
    """The episode records of every finished (encoder, seed) under ``out``."""
    runs: dict[str, dict[int, list[dict]]] = {e: {} for e in encoders}
    for encoder in encoders:
        for seed in seeds:
            done = out / encoder / f"seed_{seed}" / "records.jsonl"
            if done.is_file():
                runs[encoder][seed] = [json.loads(line) for line in done.read_text().splitlines() if line.strip()]
    return runs


def sweep(
    encoders: Sequence[str], scale: str, out: Path, results: Path, run_one: RunFn, families: Mapping[str, str]
) -> dict[str, Any]:
    """Runs every missing (encoder, seed) with ``run_one`` (which returns its episode records), rewriting ``results``
    (+ ``.md``) from every finished run on disk after each.

    Several workers may share one ``out`` (``--workers``): each run is claimed with a ``flock`` on its folder's
    ``claim`` file, a worker passes over runs another one holds, and only the worker that finishes last reports the
    sweep complete."""
    plan = SCALES[scale]
    meta = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": "2-core CPU (shared)",
        "max_steps": plan.max_steps,
        "episodes_per_instruction_and_level": plan.episodes,
        "seeds_planned": list(plan.seeds),
    }

    def report() -> dict[str, Any]:
        with claimed(results.with_name(results.name + ".lock"), wait=True):
            result = sweep_json(finished_runs(encoders, plan.seeds, out), families, scale, plan.seeds, meta)
            write_json_atomic(results, result)
            write_text_atomic(results.with_suffix(".md"), markdown(result))
        return result

    for seed in plan.seeds:  # seed-major: a partial sweep has every encoder at the same seeds
        for encoder in encoders:
            run_dir = out / encoder / f"seed_{seed}"
            done = run_dir / "records.jsonl"
            if done.is_file():
                continue
            with claimed(run_dir / "claim") as mine:
                if not mine or done.is_file():  # another worker runs it (or has just finished it)
                    continue
                records = run_one(encoder, seed, plan, run_dir)
                write_text_atomic(done, "".join(json.dumps(r, sort_keys=True) + "\n" for r in records))
            report()
    return report()


def demo_run(encoder: str, seed: int, plan: Scale, run_dir: Path, data_root: Path) -> list[dict]:
    """One matched run: the encoder's latents, fit, validate on demo_shift; returns the episode records."""
    from experiments.demo import EPISODES, prepare_data, train_and_evaluate

    log: list[dict] = []
    with claimed(data_root.parent / ".prepare.lock", wait=True):  # one worker at a time writes the shared data
        prepare_data(data_root, data_root.parent / "raw", EPISODES, log, encoder=encoder)
    overrides = [
        "--model.init_args.wam.encoder",
        encoder,
        "--seed_everything",
        str(seed),
        "--trainer.log_every_n_steps",
        str(min(25, plan.max_steps)),
    ]
    results = train_and_evaluate(data_root, run_dir, log, overrides, plan.max_steps, plan.episodes, "demo_shift")
    write_text_atomic(run_dir / "steps.json", json.dumps(log, indent=1) + "\n")
    return results["records"]


def main(args: argparse.Namespace) -> dict[str, Any]:
    """``python -m experiments.sweep encoders --scale cpu|quick``: the pretrained encoders by default."""
    from experiments.demo import REPO
    from vjepa_wam.encoders import describe_encoders, encoder_entry

    if args.workers < 1:
        raise ValueError(f"--workers {args.workers}: give 1 or more sweep processes")
    encoders = args.encoders or [r["name"] for r in describe_encoders() if r["pretrained"]]
    if not encoders:
        raise ValueError(
            "no pretrained encoders are registered: run `make encoder-pretrain` first, or name encoders with --encoders"
        )
    families = {e: encoder_entry(e).family for e in encoders}  # unknown names fail here, before any run
    data_root = REPO / args.data
    results = REPO / (
        args.results or f"benchmarks/results/encoder_sweep_{'cpu' if args.scale == 'cpu' else 'quick'}.json"
    )
    if args.workers > 1:
        run_workers(args, encoders)
    return sweep(
        encoders,
        args.scale,
        REPO / args.out / f"encoder_sweep_{args.scale}",
        results,
        lambda e, s, p, d: demo_run(e, s, p, d, data_root),
        families,
    )


def run_workers(args: argparse.Namespace, encoders: Sequence[str]) -> None:
    """``--workers N``: N sweep processes on one run folder, each with its share of the CPU cores as torch and Mesa
    threads; returns when all have stopped (the caller then reports, or runs what a failed worker left)."""
    threads = str(max(1, (os.cpu_count() or 1) // args.workers))
    env = {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, "LP_NUM_THREADS": threads}
    cmd = [sys.executable, "-m", "experiments.sweep", "encoders", "--scale", args.scale, "--encoders", *encoders,
           "--out", args.out, "--data", args.data, "--workers", "1"]
    cmd += ["--results", args.results] if args.results else []
    workers = []
    for _ in range(args.workers):
        workers.append(subprocess.Popen(cmd, env=env))
        time.sleep(1)  # the first claims its run before the next starts
    failed = [i for i, w in enumerate(workers) if w.wait() != 0]
    if failed:
        print(f"[encoder-sweep] workers {failed} stopped with an error; their runs are retried here", flush=True)
