"""``make libero-cpu``: LIBERO for real at CPU scale, with the project's own commands (docs/libero_cpu.md).

Stages, each skipped when its output exists (kill it at any point and run it again: it resumes):

1. ``expert``: scripted-expert demonstrations in the real simulator, in LIBERO's original HDF5 layout
   (``python -m data_prep.libero_expert``; every finished attempt is kept, so it resumes scene by scene);
2. ``convert``: ``vjepa-wam-prep libero-hdf5`` (the command LIBERO's own files take), ``stats``, ``text``,
   ``latents`` of the frozen tiny encoder;
3. ``policy``: ``vjepa-wam fit --config configs/libero.yaml --config configs/libero_cpu.yaml`` then
   ``vjepa-wam validate``: the in-process evaluation through ``RolloutEvaluation`` on the tasks' fixed init
   states (an interrupted validate resumes from its ``episodes.jsonl``);
   ``served``: the same checkpoint behind ``vjepa-wam serve``, driven on the same episodes by openpi's LIBERO client
   loop (``python -m experiments.libero_client``, one subprocess per task, ``served/task<NN>.jsonl``, resumable);
4. controls (``--controls``): ``blind`` (the same recipe trained and evaluated with every visual latent zeroed),
   ``swap`` (the policy sent the prompt of another task), ``expert_init`` (the expert's own success on the same
   init states).

After every stage ``--results`` (default ``benchmarks/results/libero_cpu.json``) is rewritten with what exists.

    python -m experiments.libero_cpu --out /work/libero_cpu_run [--tasks 0 5] [--demos 50] [--controls]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from data_prep.libero_expert import LABEL_CHOICES, SCENE_CHOICES, YAW_CHOICES
from experiments.demo import _bin, _last_checkpoint, convert_and_encode, run, train_and_evaluate
from vjepa_wam.core.io import write_json_atomic

REPO = Path(__file__).resolve().parents[1]
CONFIGS = (REPO / "configs" / "libero.yaml", REPO / "configs" / "libero_cpu.yaml")
SUITE = "libero_object"
TASKS = (0, 5)  # alphabet soup, tomato sauce -> basket
ENCODER = "vjepa2_1_tiny_p16_sim"
VIEWS = ("agentview_rgb", "eye_in_hand_rgb")
IMAGE_SIZE = 64
EXEC_STEPS = 4  # the protocol's 16 executed open loop fails on scripted demonstrations (docs/libero_cpu.md)
SCENES = {"reset": "LIBERO's own reset", "drawn": "objects drawn uniformly in their BDDL regions"}
LABELS = {"expert": "the expert's commands before the noise (DART)", "executed": "the executed, noisy commands"}
STAGES = ("expert", "convert", "policy", "served", "blind", "swap", "expert_init")  # the last three: --controls


def _run_at_once(cmds: Sequence[Sequence[str]], env: dict[str, str] | None = None) -> None:
    """Runs ``cmds`` as processes side by side; raises if one fails (the others are stopped)."""
    procs = []
    try:
        for cmd in cmds:
            print("+", " ".join(cmd), flush=True)
            procs.append(subprocess.Popen(list(cmd), cwd=REPO, env=env))
        codes = [p.wait() for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    if any(codes):
        raise RuntimeError(f"{len(cmds)} processes run at once exited with {codes}: see their output above")


def _protocol_values() -> dict[str, Any]:
    base = yaml.safe_load(CONFIGS[0].read_text())["data"]["init_args"]
    return {"clip_offsets": [str(o) for o in base["clip_offsets"]]}


class Pipeline:
    """The stages of one run under ``out`` (see the module docstring)."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args, self.out = args, Path(args.out).resolve()
        self.raw, self.data = self.out / "raw", self.out / "data"
        self.stage_file = self.out / "stage_seconds.json"
        self.out.mkdir(parents=True, exist_ok=True)

    # -- bookkeeping ------------------------------------------------------------------------------------
    def stage_seconds(self) -> dict[str, float]:
        return json.loads(self.stage_file.read_text()) if self.stage_file.is_file() else {}

    def timed(self, name: str, fn, *a, **k) -> Any:
        start = time.monotonic()
        print(f"== stage {name}", flush=True)
        result = fn(*a, **k)
        seconds = self.stage_seconds()
        seconds[name] = round(seconds.get(name, 0.0) + time.monotonic() - start, 1)
        write_json_atomic(self.stage_file, seconds)
        self.write_results()
        return result

    def rollout_args(self, tasks: Sequence[int | str] | None = None) -> list[str]:
        tasks = self.args.tasks if tasks is None else tasks
        return [f"--trainer.callbacks.tasks={json.dumps([str(t) for t in tasks])}",
                f"--trainer.callbacks.episodes_per_task={self.args.episodes}"]

    def env_kwargs(self, instruction: str | None = None) -> str:
        kwargs: dict[str, Any] = {"image_size": self.args.image_size, "exec_steps": self.args.exec_steps}
        if self.args.eval_max_steps:
            kwargs["max_steps"] = self.args.eval_max_steps
        if instruction is not None:
            kwargs["instruction"] = instruction
        return f"--trainer.callbacks.env_kwargs={json.dumps(kwargs)}"

    # -- stages -----------------------------------------------------------------------------------------
    def expert(self) -> None:
        if (self.raw / "libero_expert.json").is_file():
            return
        a = self.args
        cmd = [sys.executable, "-m", "data_prep.libero_expert", "--out", str(self.raw), "--suite", SUITE,
               "--demos", str(a.demos), "--image-size", str(a.image_size), "--noise", str(a.expert_noise),
               "--yaw", a.expert_yaw, "--scenes", a.expert_scenes, "--labels", a.expert_labels,
               "--correlation", str(a.expert_correlation)]
        if a.expert_workers > 1 and len(a.tasks) > 1:  # one process per task, then the set from their attempts
            groups = [a.tasks[i::a.expert_workers] for i in range(min(a.expert_workers, len(a.tasks)))]
            _run_at_once([[*cmd, "--no-summary", "--tasks", *map(str, g)] for g in groups])
        run([*cmd, "--tasks", *map(str, a.tasks)], [])

    def convert(self) -> None:
        p = _protocol_values()
        convert_and_encode(self.data, self.raw, [], VIEWS, p["clip_offsets"], CONFIGS)

    def train_eval(self, name: str, overrides: Sequence[str] = ()) -> dict:
        if len(self.records(name)) >= self.args.episodes * len(self.args.tasks):
            return {}
        return train_and_evaluate(self.data, self.out / name, [], [*self.rollout_args(), *overrides],
                                  self.args.max_steps, None, None, CONFIGS, [self.env_kwargs()])

    def swap(self) -> None:
        """The policy's checkpoint, each task sent the prompt of the next task (in ``--tasks`` order)."""
        ckpt = _last_checkpoint(self.out / "policy" / "runs")
        if ckpt is None:
            raise FileNotFoundError(f"no policy checkpoint under {self.out / 'policy' / 'runs'}: run the policy stage")
        for task, prompt in self.swapped_prompts().items():
            if len(self.records(f"swap_{task}")) >= self.args.episodes:
                continue
            runs = self.out / f"swap_{task}" / "runs"
            cmd = [_bin("vjepa-wam"), "validate", *[x for c in CONFIGS for x in ("--config", str(c))],
                   "--data.init_args.root", str(self.data), "--trainer.logger.init_args.save_dir", str(runs),
                   *self.rollout_args([task]), self.env_kwargs(prompt), "--ckpt_path", str(ckpt)]
            run(cmd, [])

    def served_file(self, task: int) -> Path:
        return self.out / "served" / f"task{task:02d}.jsonl"

    def served_records(self, task: int) -> list[dict]:
        from vjepa_wam.sim.results import latest_records, read_results

        return [dict(r) for r in latest_records(read_results(self.served_file(task)))]

    def served(self) -> None:
        """The policy's checkpoint behind ``vjepa-wam serve`` (the in-process evaluation's noise seed), the client
        loop run per task in a subprocess; the server is stopped when they end, also on an error."""
        from vjepa_wam.serve.process import serve_subprocess

        a = self.args
        todo = [t for t in a.tasks if len(self.served_records(t)) < a.episodes]
        if not todo:
            return
        ckpt = _last_checkpoint(self.out / "policy" / "runs")
        if ckpt is None:
            raise FileNotFoundError(f"no policy checkpoint under {self.out / 'policy' / 'runs'}: run the policy stage")
        serve = ["--ckpt_path", str(ckpt), *[x for c in CONFIGS for x in ("--config", str(c))],
                 "--noise-seed", str(self.noise_seed())]
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
        with serve_subprocess(serve, self.out / "served" / "server.log", timeout_s=1800, env=env, cwd=REPO) as server:
            limit = ["--max-steps", str(a.eval_max_steps)] if a.eval_max_steps else []
            # one client process per task, at once: the server batches their requests
            _run_at_once([[sys.executable, "-m", "experiments.libero_client", "--port", str(server.port), "--suite",
                           SUITE, "--task", str(task), "--episodes", str(a.episodes), "--out",
                           str(self.served_file(task)), "--image-size", str(a.image_size), "--replan-steps",
                           str(a.exec_steps), *limit] for task in todo],
                         env)

    def noise_seed(self) -> int:
        """The flow-noise seed of the in-process evaluation (``RolloutEvaluation.noise_seed`` in the config its
        validate run saved), so that the server draws each episode's noise as it did."""
        results = self.results_file("policy")
        config = results.parents[2] / "config.yaml" if results is not None else None
        if config is None or not config.is_file():
            raise FileNotFoundError(f"no in-process evaluation config under {self.out / 'policy' / 'runs'} "
                                    "(*/version_*/config.yaml beside rollouts/): run the policy stage")
        callbacks = yaml.safe_load(config.read_text())["trainer"]["callbacks"]
        (rollout,) = [c["init_args"] for c in callbacks if c["class_path"].endswith(".RolloutEvaluation")]
        if rollout.get("noise_seed") is None:
            raise ValueError(f"{config}: the in-process evaluation drew its flow noise from torch's global "
                             "generator (RolloutEvaluation noise_seed: null); a served run cannot draw the same")
        return int(rollout["noise_seed"])

    def expert_init(self) -> None:
        from data_prep.libero_expert import expert_on_init_states

        for task in self.args.tasks:
            path = self.out / f"expert_init_{task}.json"
            if not path.is_file():
                write_json_atomic(path, expert_on_init_states(SUITE, task, self.args.episodes))

    # -- results ----------------------------------------------------------------------------------------
    def swapped_prompts(self) -> dict[str, str]:
        from vjepa_wam.sim.libero import benchmark_tasks

        by_id = {t.task_id: t.language for t in benchmark_tasks().values() if t.suite == SUITE}
        tasks = list(self.args.tasks)
        others = tasks[1:] + tasks[:1] if len(tasks) > 1 else [(tasks[0] + 1) % len(by_id)]
        return {str(t): by_id[o] for t, o in zip(tasks, others)}

    def expert_progress(self, task_name: str) -> dict[str, Any]:
        """Successes and attempts of the expert's finished scenes of one task (``raw/.parts``)."""
        outcomes = []
        for part in sorted((self.raw / ".parts" / task_name).glob("scene_*.npz")):
            with np.load(part) as z:
                outcomes.append(bool(z["success"]))
        return {"succeeded": sum(outcomes), "expert_success": sum(outcomes) / len(outcomes) if outcomes else None,
                "in_progress": True}

    def results_file(self, name: str) -> Path | None:
        """The newest ``episodes.jsonl`` of the in-process evaluations of stage ``name``."""
        found = sorted((self.out / name / "runs").glob("*/version_*/rollouts/*/episodes.jsonl"),
                       key=lambda p: p.stat().st_mtime)
        return found[-1] if found else None

    def records(self, name: str) -> list[dict]:
        from vjepa_wam.sim.evaluate import read_results

        found = self.results_file(name)
        return read_results(found) if found else []

    def served_differs(self, task: int) -> list[int] | None:
        """Init states whose served outcome differs from the in-process one (of those both runs hold)."""
        key = f"task{task:02d}"
        policy = {r["init_state"]: bool(r["success"]) for r in self.records("policy") if r.get("task") == key}
        served = {r["init_state"]: bool(r["success"]) for r in self.served_records(task)}
        return sorted(i for i in policy.keys() & served.keys() if policy[i] != served[i]) if served else None

    def write_results(self) -> dict:
        from experiments.shift_sweep import cell_summary
        from vjepa_wam.sim.libero import LIBERO_PROTOCOL, benchmark_tasks

        rng = np.random.default_rng(0)
        expert = json.loads((self.raw / "libero_expert.json").read_text()) if (
            self.raw / "libero_expert.json").is_file() else {"tasks": []}
        made = {t["task_id"]: t for t in expert["tasks"]}
        by_id = {t.task_id: (name, t.language) for name, t in benchmark_tasks().items() if t.suite == SUITE}

        def rate(name: str, task: int, records: list[dict] | None = None) -> dict | None:
            records = self.records(name) if records is None else records
            flags = [bool(r["success"]) for r in records if r.get("task") == f"task{task:02d}"]
            if not flags:
                return None
            cell = cell_summary([flags], rng)
            return {"success": cell["success"], "ci95": cell["ci95"], "episodes": cell["episodes"],
                    "outcomes": flags}

        rows = []
        for task in self.args.tasks:
            name, language = by_id[task]
            if task not in made:  # the expert is still at work: what its finished attempts say so far
                made[task] = self.expert_progress(name)
            policy, blind, swap = rate("policy", task), rate("blind", task), rate(f"swap_{task}", task)
            served = rate("served", task, self.served_records(task))
            init = self.out / f"expert_init_{task}.json"
            rows.append({
                "task": name, "task_id": task, "language": language,
                "expert_success": made.get(task, {}).get("expert_success"),
                "expert_success_init_states": json.loads(init.read_text())["success"] if init.is_file() else None,
                "demos": made.get(task, {}).get("succeeded"),
                "expert_in_progress": made.get(task, {}).get("in_progress", False),
                "success": policy and policy["success"], "ci95": policy and policy["ci95"],
                "episodes": policy and policy["episodes"],
                "blind": blind and blind["success"], "blind_ci95": blind and blind["ci95"],
                "blind_episodes": blind and blind["episodes"],  # a control stopped early shows it here
                "language_swapped": swap and swap["success"], "language_swapped_ci95": swap and swap["ci95"],
                "language_swapped_episodes": swap and swap["episodes"],
                "swapped_prompt": self.swapped_prompts()[str(task)],
                "served_success": served and served["success"], "served_ci95": served and served["ci95"],
                "served_episodes": served and served["episodes"], "served_differs": self.served_differs(task),
            })
        p = LIBERO_PROTOCOL
        result = {
            "suite": SUITE, "tasks": rows,
            "protocol": {
                "init_states": "the task's fixed init states 0..episodes-1", "seed": p.seed,
                "settle_steps": p.settle_steps, "max_steps": self.args.eval_max_steps or p.max_steps[SUITE],
                "chunk": p.chunk, "exec_steps": self.args.exec_steps, "success": "LIBERO's done flag (goal predicates)",
                "episodes_per_task": self.args.episodes,
                "deviations": {
                    **({"exec_steps": f"{self.args.exec_steps} of each {p.chunk}-step chunk executed before the next "
                                      f"request (protocol {p.exec_steps}): on these scripted demonstrations a "
                                      "state-only chunk policy succeeded 19 of 20 episodes replanning every 4 steps "
                                      "and 0 of 20 every 16 (docs/experiments.md); openpi's LIBERO client replans "
                                      "every 5"} if self.args.exec_steps != p.exec_steps else {}),
                    "render_size": f"{self.args.image_size} px, the demonstrations' size (protocol 256, resized to "
                                   "224): a 2-camera render costs ~0.3 s on this CPU at any size, and the tiny "
                                   "encoder reads 64 px",
                    "encoder": f"{ENCODER} (pretrained here) instead of V-JEPA 2.1 ViT-L",
                    "text_encoder": "minilm_l6 instead of T5-XXL",
                    "training": "configs/libero_cpu.yaml: tiny predictor and expert, batch 32, "
                                f"{self.args.max_steps or 'config'} steps, float32 on one CPU",
                    "demonstrations": f"{self.args.demos} scripted-expert demonstrations per task (scenes: "
                                      f"{SCENES[self.args.expert_scenes]}, scene seeds 1000+; translation noise "
                                      f"{self.args.expert_noise} while moving, correlation "
                                      f"{self.args.expert_correlation}, stored actions: "
                                      f"{LABELS[self.args.expert_labels]}, hand turn: {self.args.expert_yaw}) "
                                      "instead of 50 human ones",
                    "served_images": f"the served run's frames: the {self.args.image_size} px render brought to "
                                     f"{p.model_size} px by the client (openpi's resize_with_pad), then to the "
                                     "encoder's side by the server",
                },
            },
            "stage_seconds": self.stage_seconds(),
            "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version(),
                        "system": platform.platform()},
            "date": time.strftime("%Y-%m-%d"),
            "run": str(self.out),
        }
        write_json_atomic(Path(self.args.results), result)
        return result

    def stages(self) -> dict[str, Any]:
        main = {"expert": (self.expert,), "convert": (self.convert,), "policy": (self.train_eval, "policy"),
                "served": (self.served,)}
        controls = {"blind": (self.train_eval, "blind", ["--model.init_args.wam.blind", "true"]),
                    "swap": (self.swap,), "expert_init": (self.expert_init,)}
        return main | controls if self.args.controls or self.args.only else main

    def run(self) -> dict:
        stages = self.stages()
        for name in self.args.only or stages:
            self.timed(name, *stages[name])
        return self.write_results()


def main(argv: Sequence[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m experiments.libero_cpu", description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(REPO / "results" / "libero_cpu"), help="run folder (resumable)")
    ap.add_argument("--tasks", type=int, nargs="+", default=list(TASKS), help=f"{SUITE} task indices")
    ap.add_argument("--demos", type=int, default=50, help="expert demonstrations per task")
    ap.add_argument("--expert-noise", type=float, default=0.3,
                    help="the expert's translation noise while moving (action units; 0: none)")
    ap.add_argument("--expert-yaw", choices=YAW_CHOICES, default="nominal",
                    help="the grasp's hand turn: per drawn scene, or one per task from its layout")
    ap.add_argument("--expert-scenes", choices=SCENE_CHOICES, default="reset",
                    help="demonstration scenes: LIBERO's own reset (as its datasets were made) or objects drawn in "
                         "their BDDL regions")
    ap.add_argument("--expert-correlation", type=float, default=0.0,
                    help="the noise's step-to-step correlation (0: white noise, which the controller averages out)")
    ap.add_argument("--expert-labels", choices=LABEL_CHOICES, default="expert",
                    help="the actions the demonstrations store: the expert's own commands before the noise (DART's "
                         "labels) or the executed ones")
    ap.add_argument("--expert-workers", type=int, default=2, help="expert processes (tasks split among them)")
    ap.add_argument("--image-size", type=int, default=IMAGE_SIZE, help="render side (demonstrations and rollouts)")
    ap.add_argument("--max-steps", type=int, default=None, help="training steps (default: configs/libero_cpu.yaml)")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes per task (protocol: 50)")
    ap.add_argument("--exec-steps", type=int, default=EXEC_STEPS,
                    help="actions executed from each 32-step chunk before the next is asked for, in process and served "
                         "(protocol: 16; see docs/libero_cpu.md for why the pipeline replans sooner)")
    ap.add_argument("--eval-max-steps", type=int, default=None, help="rollout step limit (default: the suite's)")
    ap.add_argument("--controls", action="store_true", help="also the blind, language-swapped and expert controls")
    ap.add_argument("--only", nargs="+", default=None, metavar="STAGE",
                    choices=STAGES,
                    help="run only these stages, in this order (each still needs the outputs of those before it): "
                         "for example a control in a second process while the policy trains")
    ap.add_argument("--results", default=str(REPO / "benchmarks" / "results" / "libero_cpu.json"))
    args = ap.parse_args(argv)
    result = Pipeline(args).run()
    print(json.dumps(result["tasks"], indent=2))
    return result


if __name__ == "__main__":
    main()
