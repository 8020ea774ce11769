"""Execution modes under simulated inference delay on the demo task -> benchmarks/results/control_cpu.json.

The ``make demo`` checkpoint, evaluated on the demo recipe's rollout protocol (``configs/demo.yaml``'s
RolloutEvaluation: 2 instructions x 12 episodes, ``exec_steps`` 4 of 16 predicted steps, 20 Hz) with
``noise_seed`` 0, 1, 2 (each re-rolls the policy's flow noise of every episode: 72 episodes per cell), for each
execution mode (``vjepa_wam.control``: sync, async, async_te, rtc, and the recipe's own sync_te) at inference
delays d = 0, 2, 4, 8 control steps (0, 100, 200, 400 ms at 20 Hz).  Per cell: success rate (pooled, and per
noise seed) and action jerk, the mean |second difference| of the executed continuous action dims (per episode,
averaged over the episodes).  ``sync`` and ``sync_te`` make the world wait, so the delay does not enter their
rollouts: they run at d = 0 and their rows at d > 0 are those rollouts (``rollouts_of``).

All cells run as one evaluation (the simulator workers are built once), each episode under the id
``<mode>_d<delay>_s<seed>/<episode id>`` with its cell's execution mode and the per-episode flow noise of its
seed (the same noise in every cell).  Resumable: episodes are appended to ``<out>/episodes.jsonl`` and a rerun
skips the finished ones; ``<out>/timing.json`` accumulates the wall time.  Rewrites the table of docs/control.md.

    python -m benchmarks.control [--ckpt results/demo/runs/demo/version_0/checkpoints/last.ckpt] [--seeds 0 1 2]
        [--modes sync async async_te rtc sync_te] [--delays 0 2 4 8] [--out results/control_sweep]
"""

from __future__ import annotations

import argparse
import dataclasses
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
from vjepa_wam.core.io import write_text_atomic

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


def cell_name(mode: str, delay: int, seed: int) -> str:
    return f"{mode}_d{delay}_s{seed}"


def cells(modes: Sequence[str], delays: Sequence[int], seeds: Sequence[int]) -> list[tuple[int, str, int]]:
    """(seed, mode, delay) of every rollout set to run, seed-major (a partial sweep covers every cell)."""
    return [(seed, mode, delay) for seed in seeds for delay in delays for mode in modes
            if not (mode in WAITING_MODES and delay != delays[0])]


class CellPolicy:
    """One policy for every cell of the sweep: a request of episode ``<cell>/<episode id>`` is answered under the
    plain episode id with that cell's own per-episode noise (``EpisodeNoise`` of the cell's seed), so every cell
    draws the same noise for an episode as a single evaluation with that seed would, whatever else runs beside it.
    """

    def __init__(self, policy, seeds: dict[str, int]) -> None:
        from vjepa_wam.policy import EpisodeNoise

        if not isinstance(getattr(policy, "noise", None), EpisodeNoise):
            raise TypeError("CellPolicy needs a WAMPolicy with seeded EpisodeNoise (noise_seed not None)")
        self.policy, shape = policy, policy.noise.shape
        self.noise = {cell: EpisodeNoise(seed, shape) for cell, seed in seeds.items()}
        self.calls: dict[str, list[float]] = {}  # cell -> [policy calls, their seconds]

    def act(self, requests: list) -> list[np.ndarray]:
        chunks: list[np.ndarray | None] = [None] * len(requests)
        groups: dict[str, list[int]] = {}
        for i, request in enumerate(requests):
            groups.setdefault(request.episode_id.partition("/")[0], []).append(i)
        for cell, indices in groups.items():
            self.policy.noise = self.noise[cell]
            own = [dataclasses.replace(requests[i], episode_id=requests[i].episode_id.partition("/")[2])
                   for i in indices]
            start = time.perf_counter()
            for i, chunk in zip(indices, self.policy.act(own), strict=True):
                chunks[i] = chunk
            spent = self.calls.setdefault(cell, [0, 0.0])
            spent[0], spent[1] = spent[0] + 1, spent[1] + time.perf_counter() - start
        return chunks


def run_sweep(ckpt: Path, protocol: dict, todo: Sequence[tuple[int, str, int]], out: Path, timing: dict) -> None:
    """Every cell's episodes in one evaluation (the simulator workers are built once); adds its wall time and
    each cell's policy calls and their seconds to ``timing``."""
    from vjepa_wam.policy import WAMPolicy
    from vjepa_wam.sim import list_episodes, run_evaluation

    base = list_episodes(protocol["suite"], protocol.get("tasks"), protocol["episodes_per_task"],
                         **(protocol.get("suite_kwargs") or {}))
    controls = {cell_name(m, d, s): ControlConfig(**{**protocol.get("control", {}), "mode": m, "delay_steps": d})
                for s, m, d in todo}
    episodes = [dataclasses.replace(e, episode_id=f"{cell_name(m, d, s)}/{e.episode_id}")
                for s, m, d in todo for e in base]
    seeds = {cell_name(m, d, s): s for s, m, d in todo}
    policy = CellPolicy(WAMPolicy.from_checkpoint(ckpt, "cpu", noise_seed=0), seeds)
    start = time.monotonic()
    try:
        run_evaluation(protocol["suite"], protocol.get("env_kwargs"), episodes, policy,
                       num_workers=protocol.get("num_workers", 2), out_jsonl=out / "episodes.jsonl", timeout_s=600,
                       control=lambda episode: controls[episode.episode_id.partition("/")[0]])
    finally:  # an interrupted sweep keeps what it measured
        timing["wall_s"] = round(timing.get("wall_s", 0.0) + time.monotonic() - start, 1)
        for cell, (calls, seconds) in policy.calls.items():
            before = timing.setdefault("policy", {}).get(cell, [0, 0.0])
            timing["policy"][cell] = [before[0] + calls, round(before[1] + seconds, 3)]
        write_json("timing.json", timing, out)


def row(records: Sequence[dict], mode: str, delay: int, seeds: Sequence[int], exec_steps: int, fps: int,
        measured_delay: int, policy_calls: dict | None = None) -> dict:
    """One table row from the sweep's records (those of ``mode`` at ``measured_delay``, per seed) and the policy
    calls of its cells (``cell -> [calls, seconds]``)."""
    per_seed = [[r for r in records if r["episode_id"].partition("/")[0] == cell_name(mode, measured_delay, seed)]
                for seed in seeds]
    if not all(per_seed):
        raise ValueError(f"no finished episodes of {mode} at d = {measured_delay} for some of the seeds {seeds}")
    pooled = [r for rs in per_seed for r in rs]
    rates = [float(np.mean([r["success"] for r in rs])) for rs in per_seed]

    def jerk(rs):
        return float(np.mean([r["jerk"] for r in rs if r["jerk"] is not None]))

    entry = {
        "mode": mode, "delay": delay, "latency_ms": round(1000 * delay / fps),
        "horizon": max(exec_steps, delay) if mode not in WAITING_MODES else exec_steps,
        "episodes": len(pooled), "successes": int(sum(r["success"] for r in pooled)),
        "success_rate": float(np.mean([r["success"] for r in pooled])),
        "success_rate_per_seed": dict(zip(map(str, seeds), rates)),
        "success_rate_seed_std": statistics.stdev(rates) if len(rates) > 1 else 0.0,
        "jerk": jerk(pooled), "jerk_per_seed": {str(s): jerk(rs) for s, rs in zip(seeds, per_seed)},
        "mean_steps": float(np.mean([r["steps"] for r in pooled])),
        "episode_seconds": float(np.mean([r["seconds"] for r in pooled])),
    }
    calls = [(policy_calls or {}).get(cell_name(mode, measured_delay, s)) for s in seeds]
    if all(calls):
        entry["policy_ms_per_call"] = round(1000 * sum(c[1] for c in calls) / sum(c[0] for c in calls), 1)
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
    write_text_atomic(DOCS, pattern.sub(lambda _: block, page))


def main(argv: Sequence[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.control", description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", type=Path, default=None, help="checkpoint (default: the newest make demo one)")
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "demo.yaml", help="rollout protocol source")
    ap.add_argument("--modes", nargs="+", default=["sync", "async", "async_te", "rtc", "sync_te"])
    ap.add_argument("--delays", nargs="+", type=int, default=[0, 2, 4, 8])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="policy noise seeds")
    ap.add_argument("--out", type=Path, default=REPO / "results" / "control_sweep", help="per-cell JSONL")
    ap.add_argument("--episodes-per-task", type=int, default=None, help="default: the config's (a smaller smoke run)")
    ap.add_argument("--no-docs", action="store_true", help="do not rewrite the table of docs/control.md")
    args = ap.parse_args(argv)
    ckpt = (args.ckpt or default_checkpoint()).resolve()
    if not ckpt.is_file():
        raise FileNotFoundError(f"checkpoint {ckpt} does not exist")
    protocol = rollout_protocol(args.config)
    todo = cells(args.modes, args.delays, args.seeds)
    if args.episodes_per_task is not None:
        protocol["episodes_per_task"] = args.episodes_per_task
    args.out.mkdir(parents=True, exist_ok=True)
    timing_path = args.out / "timing.json"
    timing = json.loads(timing_path.read_text()) if timing_path.is_file() else {}

    import torch

    torch.set_num_threads(1)  # the simulator workers use the other core
    run_sweep(ckpt, protocol, todo, args.out, timing)
    return report(args, ckpt, protocol, timing)


def report(args: argparse.Namespace, ckpt: Path, protocol: dict, timing: dict) -> dict:
    from vjepa_wam.sim.evaluate import env_spec
    from vjepa_wam.sim.results import read_results

    spec = env_spec(protocol["suite"], protocol.get("env_kwargs"), args.out / "workers" / "spec.log")
    exec_steps, fps = spec.exec_steps, spec.fps
    records = read_results(args.out / "episodes.jsonl")
    rows = [row(records, mode, delay, args.seeds, exec_steps, fps, args.delays[0] if mode in WAITING_MODES else delay,
                timing.get("policy", {})) for mode in args.modes for delay in args.delays]
    defaults = ControlConfig(**protocol.get("control", {}))
    payload = {
        "rows": rows, "machine": {**machine(), "cpu": "2-core CPU, shared with other jobs"},
        "date": time.strftime("%Y-%m-%d"), "checkpoint": shown(ckpt),
        "command": "make control-sweep (python -m benchmarks.control)",
        "demo_eval": demo_eval(ckpt),
        "protocol": {"suite": protocol["suite"], "episodes_per_seed": rows[0]["episodes"] // len(args.seeds),
                     "env_kwargs": protocol.get("env_kwargs"), "exec_steps": exec_steps, "control_hz": fps,
                     "noise_seeds": list(args.seeds), "ensemble_decay": defaults.ensemble_decay,
                     "max_guidance": defaults.max_guidance},
        "wall_s": timing["wall_s"],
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


def shown(path: Path) -> str:
    """A path as the JSON records it: from the repository's ``results/`` on (another checkout's included)."""
    parts = path.parts
    return str(Path(*parts[len(parts) - parts[::-1].index("results") - 1:])) if "results" in parts else str(path)


def demo_eval(ckpt: Path) -> dict | None:
    """``make demo``'s own validation of the checkpoint (its eval.json), when the checkpoint is in a demo output."""
    path = ckpt.parents[4] / "eval.json" if len(ckpt.parents) > 4 else None
    if path is None or not path.is_file():
        return None
    summary = json.loads(path.read_text())
    return {"path": shown(path), "success_rate": summary["success_rate"], "episodes": summary["episodes"],
            "date": summary.get("date")}


if __name__ == "__main__":
    main()
