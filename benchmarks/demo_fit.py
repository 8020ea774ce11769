"""The demo's training step, as `make demo` runs it: `vjepa-wam fit --config configs/demo.yaml` on the demo's data,
one process against two data-parallel CPU ranks (DDP over gloo, half the batch each, the same global batch of 32).

Each variant is a real fit of ``--steps`` steps in its own processes; the step time is read from the TensorBoard
event times of ``train/loss`` between the step ``--skip`` and the last logged step, so start-up and the first
steps are left out.  The variants run interleaved, ``--rounds`` times, because this machine's speed drifts within
minutes; the ratio is taken per round (the two fits of one round ran minutes apart).

    python benchmarks/demo_fit.py --data results/demo/data        # -> benchmarks/results/demo_fit_cpu.json

``--data``: a demo data root (written by `make demo`).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.common import machine, write_json
from experiments.demo import DEMO_CONFIG, _bin, run

VARIANTS = {
    "one_process": ["--trainer.devices", "1", "--trainer.strategy", "auto", "--data.init_args.batch_size", "32",
                    "--data.init_args.num_workers", "1"],
    "two_ranks": ["--trainer.devices", "2", "--trainer.strategy", "ddp", "--data.init_args.batch_size", "16",
                  "--data.init_args.num_workers", "0"],
}


def step_seconds(run_dir: Path, skip: int) -> float:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted(run_dir.rglob("events.out.tfevents.*"))
    if not files:
        raise FileNotFoundError(f"no TensorBoard events under {run_dir}")
    acc = EventAccumulator(str(files[-1]), size_guidance={"scalars": 0})
    acc.Reload()
    events = [e for e in acc.Scalars("train/loss") if e.step >= skip]
    if len(events) < 2:
        raise ValueError(f"{run_dir}: fewer than two logged steps after step {skip}")
    return (events[-1].wall_time - events[0].wall_time) / (events[-1].step - events[0].step)


def fit(data: Path, out: Path, steps: int, extra: list[str]) -> None:
    """One ``vjepa-wam fit`` of the demo config, through the demo pipeline's own runner (offline, the checkout on
    the import path)."""
    run([_bin("vjepa-wam"), "fit", "--config", str(DEMO_CONFIG), "--data.init_args.root", str(data),
         "--data.init_args.global_batch_size", "32", "--trainer.logger.init_args.save_dir", str(out),
         "--trainer.max_steps", str(steps), "--trainer.val_check_interval", str(steps), *extra], [])


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True, help="demo data root (make demo writes results/demo/data)")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--skip", type=int, default=50, help="logged steps before this one are left out")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    args = parser.parse_args(argv)
    rounds = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            row = {}
            order = list(VARIANTS) if r % 2 == 0 else list(VARIANTS)[::-1]
            for name in order:
                run_dir = Path(tmp) / f"{name}_{r}"
                fit(Path(args.data), run_dir, args.steps, VARIANTS[name])
                row[name] = round(step_seconds(run_dir, args.skip), 4)
                print(f"round {r} {name}: {row[name]} s/step", flush=True)
            row["ratio"] = round(row["two_ranks"] / row["one_process"], 3)
            rounds.append(row)
    ratios = [r["ratio"] for r in rounds]
    result = {
        "what": "the demo's fit (configs/demo.yaml, global batch 32): seconds per step, one process (batch 32, one "
                "dataloader worker) against two DDP ranks on the CPU (batch 16 each, gloo, batches read in-process)",
        "steps": args.steps, "skip": args.skip, "rounds": rounds,
        "ratio_two_ranks_over_one": {"mean": round(statistics.mean(ratios), 3), "min": min(ratios),
                                     "max": max(ratios)},
        "machine": machine(),
    }
    path = write_json("demo_fit_cpu.json", result, Path(args.out) if args.out else None)
    print(f"two ranks / one process: {result['ratio_two_ranks_over_one']} -> {path}")
    return result


if __name__ == "__main__":
    main()
