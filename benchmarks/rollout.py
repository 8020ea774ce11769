"""Rollout throughput on CPU -> benchmarks/results/rollout_cpu.json.

For LIBERO (libero_spatial task 0, the protocol's two 256 px cameras) and the demo task (one 64 px camera),
with 1, 2 and 4 worker processes: env steps per second of the whole evaluation (worker start, simulator
build and resets included; settling steps counted), with a constant policy so the simulator is what is
measured.  Also the demo's scripted-expert demonstration generation (episodes, seconds, expert success), and the rollout
callback across Lightning DDP ranks (``--ranks``): ``Trainer.validate`` on 1 and 2 CPU ranks, one simulator worker
per rank, the same demo episodes, timed on rank 0 from the start of its share to the gathered records (the wait for
the slowest rank included).  The machine has 2 cores: more than 2 workers only shows the oversubscription cost.
``--update`` keeps the entries of the results file that this run does not measure.

    python benchmarks/rollout.py [--workers 1 2 4] [--libero-steps 64] [--demo-episodes 4] [--demo-gen 100] \
        [--ranks 1 2] [--rank-episodes 8] [--update]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, TensorDataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import RESULTS, machine, write_json
from vjepa_wam.callbacks.rollout_eval import RolloutEvaluation
from vjepa_wam.sim import list_episodes, run_evaluation


class ZeroPolicy:
    """Holds the arm still (gripper open): never succeeds, so every episode runs to its step limit."""

    def __init__(self, steps: int, gripper: float) -> None:
        self.chunk_KA = np.zeros((steps, 7))
        self.chunk_KA[:, 6] = gripper
        self.calls = 0

    def act(self, requests):
        self.calls += 1
        return [self.chunk_KA for _ in requests]


def measure(
    suite: str, env_kwargs: dict, episodes_per_worker: int, workers: int, settle_steps: int, policy: ZeroPolicy
) -> dict:
    episodes = list_episodes(suite, tasks=["0"], episodes_per_task=episodes_per_worker * workers)
    with tempfile.TemporaryDirectory() as tmp:
        summary = run_evaluation(
            suite, env_kwargs, episodes, policy, num_workers=workers, out_jsonl=Path(tmp) / "bench.jsonl", timeout_s=900
        )
    steps = sum(r["steps"] + settle_steps for r in summary.records)
    return {
        "suite": suite,
        "workers": workers,
        "episodes": len(episodes),
        "env_steps": steps,
        "wall_s": round(summary.seconds, 2),
        "env_steps_per_s": round(steps / summary.seconds, 1),
        "mean_episode_s": round(float(np.mean([r["seconds"] for r in summary.records])), 2),
        "policy_calls": policy.calls,
        "failures": sorted({r["failure_reason"] for r in summary.records}),
    }


class RolloutModule(L.LightningModule):
    """A LightningModule whose policy is a :class:`ZeroPolicy`: the ranks benchmark measures the simulation, as the
    worker benchmark does."""

    def __init__(self) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(1, 1)

    def validation_step(self, batch, batch_idx):
        return None

    def rollout_policy(self, noise_seed=0):
        return ZeroPolicy(8, 1.0)


def ranks_child(out: str, ranks: int, episodes: int) -> None:
    """One ``Trainer.validate`` of the rollout callback on ``ranks`` CPU ranks (Lightning's launcher re-runs this
    script with the same arguments for the other ranks)."""
    callback = RolloutEvaluation(suite="demo", episodes_per_task=episodes // 2, num_workers=1, video_episodes=0,
                                 timeout_s=900)
    trainer = L.Trainer(accelerator="cpu", devices=ranks, strategy="ddp" if ranks > 1 else "auto", logger=False,
                        default_root_dir=out, callbacks=[callback], enable_progress_bar=False,
                        enable_model_summary=False, enable_checkpointing=False)
    trainer.validate(RolloutModule(), DataLoader(TensorDataset(torch.zeros(ranks, 1)), batch_size=1))


def measure_ranks(ranks: int, episodes: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        cmd = [sys.executable, __file__, "_ranks", tmp, str(ranks), str(episodes)]
        subprocess.run(cmd, check=True, env=env, capture_output=True, timeout=3600)
        step = Path(tmp) / "rollouts" / "0"
        results = json.loads((step / "results.json").read_text())
        records = [json.loads(line) for line in (step / "episodes.jsonl").read_text().splitlines()]
    steps = sum(r["steps"] for r in records)
    return {
        "suite": "demo",
        "ranks": ranks,
        "workers_per_rank": 1,
        "episodes": len(records),
        "env_steps": steps,
        "wall_s": round(results["seconds"], 2),
        "env_steps_per_s": round(steps / results["seconds"], 1),
        "mean_episode_s": round(float(np.mean([r["seconds"] for r in records])), 2),
    }


def main() -> None:
    if sys.argv[1:2] == ["_ranks"]:
        ranks_child(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workers", type=int, nargs="*", default=[1, 2, 4], help="worker counts to measure")
    parser.add_argument("--libero-steps", type=int, default=64, help="policy steps per LIBERO episode")
    parser.add_argument("--libero-episodes", type=int, default=2, help="LIBERO episodes per worker")
    parser.add_argument("--demo-episodes", type=int, default=4, help="demo episodes per worker (60 steps each)")
    parser.add_argument("--demo-gen", type=int, default=100, help="expert demonstrations to generate (0: skip)")
    parser.add_argument("--ranks", type=int, nargs="*", default=[1, 2], help="DDP rank counts of the callback")
    parser.add_argument("--rank-episodes", type=int, default=8, help="demo episodes of each ranks measurement")
    parser.add_argument("--update", action="store_true", help="keep the file's entries this run does not measure")
    args = parser.parse_args()
    payload = json.loads((RESULTS / "rollout_cpu.json").read_text()) if args.update else {}
    results = []
    for workers in args.workers:
        results.append(measure("demo", {}, args.demo_episodes, workers, 0, ZeroPolicy(8, 1.0)))
        print(results[-1], flush=True)
        results.append(
            measure(
                "libero_spatial",
                {"max_steps": args.libero_steps},
                args.libero_episodes,
                workers,
                10,
                ZeroPolicy(32, -1.0),
            )
        )
        print(results[-1], flush=True)
    if args.workers:
        payload |= {
            "machine": machine(),
            "rollouts": results,
            "notes": "end-to-end env steps/s incl. worker start, simulator build and resets; renders only "
            "the frames the policy uses (2 per decision); MuJoCo 3.3.2 EGL/llvmpipe on CPU",
        }
    if args.demo_gen:
        from experiments.demo_gen import generate_demos

        with tempfile.TemporaryDirectory() as tmp:
            summary = generate_demos(tmp, episodes=args.demo_gen, seed=0, workers=2)
        payload["demo_generation"] = {
            k: summary[k]
            for k in ("attempted", "succeeded", "expert_success_rate", "seconds", "workers", "mean_length")
        }
        print(payload["demo_generation"], flush=True)
    if args.ranks:
        rows = [measure_ranks(n, args.rank_episodes) for n in args.ranks]
        for row in rows:
            print(row, flush=True)
        payload["ranks"] = {
            "machine": machine(),
            "rollouts": rows,
            "notes": "RolloutEvaluation in Trainer.validate (Lightning DDP, gloo) on N CPU ranks, one simulator "
            "worker each, the same episodes split by rank; wall_s on rank 0 from the start of its share to the "
            "gathered records (the wait for the other rank included); worker start and simulator builds included",
        }
    print(write_json("rollout_cpu.json", payload))


if __name__ == "__main__":
    main()
