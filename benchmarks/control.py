"""Execution modes under simulated inference delay on the demo task -> benchmarks/results/control_cpu.json.

The ``make demo`` checkpoint, evaluated on the demo recipe's rollout protocol (``configs/demo.yaml``'s
RolloutEvaluation: 2 instructions x 12 episodes, ``exec_steps`` 4 of 16 predicted steps, 20 Hz) with
``noise_seed`` 0, 1, 2 (each re-rolls the policy's flow noise of every episode: 72 episodes per cell), for each
execution mode (``vjepa_wam.control``: sync, async, async_te, rtc, and the recipe's own sync_te) at inference
delays d = 0, 2, 4, 8 control steps (0, 100, 200, 400 ms at 20 Hz).  Per cell: success rate (pooled, and per
noise seed) and action jerk, the mean |second difference| of the executed continuous action dims (per episode,
averaged over the episodes).  ``sync`` and ``sync_te`` make the world wait, so the delay does not enter their
rollouts: they run at d = 0 and their rows at d > 0 are those rollouts (``rollouts_of``).

Resumable: every cell appends its episodes to ``<out>/<mode>_d<delay>_s<seed>.jsonl`` and a rerun skips the
finished ones; ``<out>/timing.json`` accumulates each cell's wall time.  Rewrites the table of docs/control.md.

    python -m benchmarks.control [--ckpt results/demo/runs/demo/version_0/checkpoints/last.ckpt] [--seeds 0 1 2]
        [--modes sync async async_te rtc sync_te] [--delays 0 2 4 8] [--out results/control_sweep]
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml

from benchmarks.common import RESULTS, machine, write_json
from vjepa_wam.control import ControlConfig

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs" / "control.md"
TABLE_BEGIN, TABLE_END = "<!-- control-sweep table: begin -->", "<!-- control-sweep table: end -->"
WAITING_MODES = ("sync", "sync_te")  # the world waits: one rollout set serves every delay


def rollout_protocol(config: Path) -> dict:
    """The RolloutEvaluation init_args of a training config (suite, episodes, env_kwargs, workers, control)."""
    callbacks = yaml.safe_load(config.read_text())["trainer"]["callbacks"]
    for callback in callbacks:
        if callback["class_path"].endswith("RolloutEvaluation"):
            return dict(callback["init_args"])
    raise ValueError(f"{config}: no vjepa_wam.callbacks.RolloutEvaluation among trainer.callbacks")


def default_checkpoint() -> Path:
    found = sorted((REPO / "results" / "demo" / "runs").glob("*/version_*/checkpoints/last.ckpt"),
                   key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError("no results/demo/runs/*/version_*/checkpoints/last.ckpt: run `make demo` first, "
                                "or pass --ckpt")
    return found[-1]


def cells(modes: Sequence[str], delays: Sequence[int], seeds: Sequence[int]) -> list[tuple[int, str, int]]:
    """(seed, mode, delay) of every rollout set to run, seed-major (a partial sweep covers every cell)."""
    return [(seed, mode, delay) for seed in seeds for delay in delays for mode in modes
            if not (mode in WAITING_MODES and delay != delays[0])]


def run_cell(module, protocol: dict, seed: int, mode: str, delay: int, out: Path, timing: dict) -> None:
    from vjepa_wam.policy import WAMPolicy
    from vjepa_wam.sim import list_episodes, run_evaluation

    name = f"{mode}_d{delay}_s{seed}"
    control = ControlConfig(**{**protocol.get("control", {}), "mode": mode, "delay_steps": delay})
    episodes = list_episodes(protocol["suite"], protocol.get("tasks"), protocol["episodes_per_task"],
                             **(protocol.get("suite_kwargs") or {}))
    start = time.monotonic()
    summary = run_evaluation(protocol["suite"], protocol.get("env_kwargs"), episodes,
                             WAMPolicy(module, "cpu", noise_seed=seed), num_workers=protocol.get("num_workers", 2),
                             out_jsonl=out / f"{name}.jsonl", timeout_s=600, control=control)
    timing[name] = round(timing.get(name, 0.0) + time.monotonic() - start, 1)
    write_json("timing.json", timing, out)
    print(f"{name}: success {summary.success_rate:.3f} jerk {summary.tables['pooled']['jerk']:.4f} "
          f"({time.monotonic() - start:.0f} s)", flush=True)


def row(out: Path, mode: str, delay: int, seeds: Sequence[int], exec_steps: int, fps: int, timing: dict,
        measured_delay: int) -> dict:
    from vjepa_wam.sim.evaluate import read_results

    names = [f"{mode}_d{measured_delay}_s{seed}" for seed in seeds]
    per_seed = [read_results(out / f"{name}.jsonl") for name in names]
    records = [r for rs in per_seed for r in rs]
    jerks = [r["jerk"] for r in records if r["jerk"] is not None]
    rates = [float(np.mean([r["success"] for r in rs])) for rs in per_seed]
    entry = {
        "mode": mode, "delay": delay, "latency_ms": round(1000 * delay / fps),
        "horizon": max(exec_steps, delay) if mode not in WAITING_MODES else exec_steps,
        "episodes": len(records), "successes": int(sum(r["success"] for r in records)),
        "success_rate": float(np.mean([r["success"] for r in records])),
        "success_rate_per_seed": dict(zip(map(str, seeds), rates)),
        "success_rate_seed_std": statistics.stdev(rates) if len(rates) > 1 else 0.0,
        "jerk": float(np.mean(jerks)), "jerk_per_seed": {
            str(s): float(np.mean([r["jerk"] for r in rs if r["jerk"] is not None])) for s, rs in zip(seeds, per_seed)},
        "mean_steps": float(np.mean([r["steps"] for r in records])),
        "seconds": round(sum(timing.get(n, 0.0) for n in names), 1),
    }
    if measured_delay != delay:
        entry["rollouts_of"] = {"mode": mode, "delay": measured_delay}  # the world waits: the same rollouts
    return entry


def table(rows: Sequence[dict], modes: Sequence[str], delays: Sequence[int]) -> str:
    """Markdown: one line per mode, success (jerk) per delay."""
    by_key = {(r["mode"], r["delay"]): r for r in rows}
    lines = ["| mode | " + " | ".join(f"d = {d} ({by_key[(modes[0], d)]['latency_ms']} ms)" for d in delays) + " |",
             "|---|" + "---|" * len(delays)]
    for mode in modes:
        cells_ = [by_key[(mode, d)] for d in delays]
        lines.append(f"| `{mode}` | " + " | ".join(
            f"{c['success_rate']:.2f} ± {c['success_rate_seed_std']:.2f} ({c['jerk']:.3f})" for c in cells_) + " |")
    return "\n".join(lines)


def write_docs_table(text: str, header: str) -> None:
    """Replaces the table between the markers of docs/control.md (the prose around it is kept)."""
    page = DOCS.read_text()
    pattern = re.compile(re.escape(TABLE_BEGIN) + ".*?" + re.escape(TABLE_END), re.DOTALL)
    if not pattern.search(page):
        raise ValueError(f"{DOCS} has no {TABLE_BEGIN} ... {TABLE_END} block to rewrite")
    block = f"{TABLE_BEGIN}\n{header}\n\n{text}\n{TABLE_END}"
    tmp = DOCS.with_suffix(".md.tmp")
    tmp.write_text(pattern.sub(lambda _: block, page))
    tmp.replace(DOCS)


def main(argv: Sequence[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.control", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", type=Path, default=None, help="checkpoint (default: the newest make demo one)")
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "demo.yaml", help="rollout protocol source")
    ap.add_argument("--modes", nargs="+", default=["sync", "async", "async_te", "rtc", "sync_te"])
    ap.add_argument("--delays", nargs="+", type=int, default=[0, 2, 4, 8])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="policy noise seeds")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "control_sweep", help="per-cell JSONL")
    ap.add_argument("--no-docs", action="store_true", help="do not rewrite the table of docs/control.md")
    args = ap.parse_args(argv)
    ckpt = (args.ckpt or default_checkpoint()).resolve()
    if not ckpt.is_file():
        raise FileNotFoundError(f"checkpoint {ckpt} does not exist")
    protocol = rollout_protocol(args.config)
    args.out.mkdir(parents=True, exist_ok=True)
    timing_path = args.out / "timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.is_file() else {}

    import torch

    from vjepa_wam.modules import WorldActionTraining

    torch.set_num_threads(1)  # the simulator workers use the other core
    module = WorldActionTraining.load_from_checkpoint(str(ckpt), map_location="cpu").eval()
    for seed, mode, delay in cells(args.modes, args.delays, args.seeds):
        run_cell(module, protocol, seed, mode, delay, args.out, timing)
    return report(args, ckpt, protocol, timing)


def report(args: argparse.Namespace, ckpt: Path, protocol: dict, timing: dict) -> dict:
    from vjepa_wam.sim import make_env

    env = make_env(protocol["suite"], **(protocol.get("env_kwargs") or {}))
    exec_steps, fps = env.spec.exec_steps, env.spec.fps
    env.close()
    rows = [row(args.out, mode, delay, args.seeds, exec_steps, fps, timing,
                args.delays[0] if mode in WAITING_MODES else delay) for mode in args.modes for delay in args.delays]
    defaults = ControlConfig(**protocol.get("control", {}))
    payload = {
        "rows": rows, "machine": {**machine(), "cpu": "2-core CPU, shared with other jobs"},
        "date": time.strftime("%Y-%m-%d"), "checkpoint": str(ckpt),
        "command": "make control-sweep (python -m benchmarks.control)",
        "demo_eval": demo_eval(ckpt),
        "protocol": {"suite": protocol["suite"], "episodes_per_seed": rows[0]["episodes"] // len(args.seeds),
                     "env_kwargs": protocol.get("env_kwargs"), "exec_steps": exec_steps, "control_hz": fps,
                     "noise_seeds": list(args.seeds), "ensemble_decay": defaults.ensemble_decay,
                     "max_guidance": defaults.max_guidance},
        "wall_s": round(sum(timing.values()), 1),
        "notes": "success_rate pools the seeds' episodes; jerk = mean |second difference| of the executed "
                 "continuous action dims, per episode, averaged; sync and sync_te rows at d > 0 are their d = 0 "
                 "rollouts (the world waits)",
    }
    path = write_json("control_cpu.json", payload, RESULTS)
    if not args.no_docs:
        header = (f"Success ± std over noise seeds (jerk), {payload['date']}, {payload['machine']['cpu']}, "
                  f"{rows[0]['episodes']} episodes per cell, `make control-sweep` ({payload['wall_s']:.0f} s):")
        write_docs_table(table(rows, args.modes, args.delays), header)
    print(f"-> {path}")
    return payload


def demo_eval(ckpt: Path) -> dict | None:
    """``make demo``'s own validation of the checkpoint (its eval.json), when the checkpoint is in a demo output."""
    path = ckpt.parents[4] / "eval.json" if len(ckpt.parents) > 4 else None
    if path is None or not path.is_file():
        return None
    summary = json.loads(path.read_text())
    return {"path": str(path), "success_rate": summary["success_rate"], "episodes": summary["episodes"],
            "date": summary.get("date")}


if __name__ == "__main__":
    main()
