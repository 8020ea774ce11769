"""Scripted-expert demonstrations of the demo task, written in the original LIBERO HDF5 layout.

One HDF5 file per instruction (``reach_the_red_cube_demo.hdf5``, ``reach_the_green_cube_demo.hdf5``), so
``vjepa-wam-prep libero-hdf5`` ingests them like LIBERO.  Per file::

    data                      attrs: problem_info (JSON, language_instruction), env_name, env_args (JSON),
                                     num_demos, total, fps, image_orientation, frame_alignment
    data/demo_i               attrs: num_samples, seed
    data/demo_i/actions       (T, 7) float64   OSC_POSE delta actions of the expert
    data/demo_i/obs/agentview_rgb     (T, H, W, 3) uint8   [eye_in_hand_rgb with the wrist view]
    data/demo_i/obs/ee_states         (T, 6) float64  eef position + axis-angle
    data/demo_i/obs/gripper_states    (T, 2) float64  gripper qpos
    data/demo_i/obs/joint_states      (T, 7) float64  arm joint positions
    data/demo_i/dones, rewards        (T,)

Observation t precedes action t (``frame_alignment = "observation_before_action"``: the observation the expert
chose action t from; LIBERO's own files store the observation after each action instead).  Images are stored
exactly as the policy sees them in the simulator (upright, ``image_orientation = "as_observed"``), unlike
LIBERO's own files which are upside down.  Demonstration seeds are ``seed, seed + 1, ...``; evaluation seeds start at
``vjepa_wam.sim.demo.EVAL_SEED_OFFSET``, so no evaluation scene is a training scene.  Episodes whose expert
fails are not written (the summary counts them).

CLI: ``python -m experiments.demo_gen --out data/demo/raw --episodes 100 --seed 0 --workers 2``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vjepa_wam.core.io import atomic_path, write_json_atomic

CAMERA_KEYS = {"agentview": "agentview_rgb", "wrist": "eye_in_hand_rgb"}  # view -> LIBERO HDF5 key
_ENVS: dict[tuple, Any] = {}  # one simulator per process and configuration


def _worker_env(cameras: tuple[str, ...], image_size: int, max_steps: int, blind: bool) -> Any:
    key = (cameras, image_size, max_steps, blind)
    if key not in _ENVS:
        from vjepa_wam.sim.demo import DemoEnv

        _ENVS[key] = DemoEnv(cameras=cameras, image_size=image_size, max_steps=max_steps, blind=blind)
    return _ENVS[key]


def record_demo(env: Any, seed: int, noise: float = 0.0) -> dict[str, Any]:
    """Runs the expert from ``seed``; returns the trajectory arrays and whether it succeeded.

    ``noise`` > 0 perturbs the executed translation (temporally correlated Gaussian, std ``noise`` in action
    units) while the recorded action stays the expert's clean action at the visited state (DART-style noise
    injection): the demonstrations then show how to recover from the drift a learned policy produces.
    """
    obs = env.reset(seed=seed)
    rng = np.random.default_rng((seed, 17))
    drift = np.zeros(3)
    frames: dict[str, list[np.ndarray]] = {c: [] for c in env.spec.cameras}
    ee, gripper, joints, actions = [], [], [], []
    success = False
    for _ in range(env.spec.max_steps):
        state = env.robot_state()
        for camera in env.spec.cameras:
            frames[camera].append(obs.images[camera])
        ee.append(np.concatenate([state["eef_pos"], state["eef_axis_angle"]]))
        gripper.append(state["gripper_qpos"])
        joints.append(state["joint_pos"])
        actions.append(env.expert_action())
        executed = actions[-1].copy()
        if noise > 0:
            drift = 0.7 * drift + np.sqrt(1 - 0.7**2) * rng.normal(0.0, noise, size=3)
            executed[:3] = np.clip(executed[:3] + drift, -1.0, 1.0)
        _, success = env.step(executed, render=False)
        if success:
            break  # the frame after the last action is never stored: not rendered
        obs = env.observation()
    return {
        "seed": seed,
        "success": bool(success),
        "target": env.target,
        "instruction": obs.instruction,
        "images": {c: np.stack(v) for c, v in frames.items()},
        "ee_states": np.stack(ee),
        "gripper_states": np.stack(gripper),
        "joint_states": np.stack(joints),
        "actions": np.stack(actions),
    }


def _run_seeds(args: tuple[list[int], tuple[str, ...], int, int, bool, float]) -> list[dict[str, Any]]:
    seeds, cameras, image_size, max_steps, blind, noise = args
    env = _worker_env(cameras, image_size, max_steps, blind)
    return [record_demo(env, seed, noise) for seed in seeds]


def _write_file(path: Path, instruction: str, demos: list[dict[str, Any]], env_args: dict[str, Any]) -> None:
    import h5py

    with atomic_path(path) as temp, h5py.File(temp, "w") as handle:
        data = handle.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": instruction, "problem_name": "demo_reach"})
        data.attrs["env_name"] = "vjepa_wam.sim.demo:DemoEnv"
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["fps"] = 20
        data.attrs["image_orientation"] = "as_observed"
        data.attrs["frame_alignment"] = "observation_before_action"  # no MuJoCo states to tell it by
        data.attrs["num_demos"] = len(demos)
        data.attrs["total"] = int(sum(len(d["actions"]) for d in demos))
        for index, demo in enumerate(demos):
            group = data.create_group(f"demo_{index}")
            steps = len(demo["actions"])
            group.attrs["num_samples"], group.attrs["seed"] = steps, demo["seed"]
            group.create_dataset("actions", data=demo["actions"].astype(np.float64))
            group.create_dataset("dones", data=(np.arange(steps) == steps - 1).astype(np.uint8))
            group.create_dataset("rewards", data=(np.arange(steps) == steps - 1).astype(np.float64))
            obs = group.create_group("obs")
            for camera, frames in demo["images"].items():
                obs.create_dataset(CAMERA_KEYS[camera], data=frames, compression="gzip", compression_opts=1)
            for key in ("ee_states", "gripper_states", "joint_states"):
                obs.create_dataset(key, data=demo[key].astype(np.float64))


def generate_demos(
    out_dir: str | Path,
    episodes: int = 100,
    seed: int = 0,
    workers: int = 2,
    cameras: Sequence[str] = ("agentview",),
    image_size: int = 64,
    max_steps: int = 80,
    blind: bool = False,
    noise: float = 0.0,
) -> dict[str, Any]:
    """Generates ``episodes`` expert attempts (seeds ``seed..seed+episodes-1``) with ``workers`` processes.

    Returns (and writes to ``<out_dir>/demo_gen.json``) a summary: attempted, succeeded, expert success
    rate, seconds, the files and demos per instruction.
    """
    if episodes < 1 or workers < 1:
        raise ValueError(f"episodes and workers must be >= 1, got episodes={episodes}, workers={workers}")
    if noise < 0:
        raise ValueError(f"noise={noise}: expected >= 0 (std of the executed-action perturbation)")
    for camera in cameras:
        if camera not in CAMERA_KEYS:
            raise ValueError(f"unknown demo camera {camera!r}; expected some of {list(CAMERA_KEYS)}")
    from vjepa_wam.sim.demo import task_layout
    from vjepa_wam.sim.worker import select_gl_backend

    start = time.monotonic()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("MUJOCO_GL", select_gl_backend(sys.executable))
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    seeds = list(range(seed, seed + episodes))
    jobs = [
        (seeds[i::workers], tuple(cameras), image_size, max_steps, blind, noise) for i in range(min(workers, episodes))
    ]
    if len(jobs) == 1:
        results = _run_seeds(jobs[0])
    else:
        with mp.get_context("spawn").Pool(len(jobs)) as pool:
            results = [demo for chunk in pool.map(_run_seeds, jobs) for demo in chunk]
    results.sort(key=lambda d: d["seed"])
    env_args = {"cameras": list(cameras), "image_size": image_size, "max_steps": max_steps, "blind": blind,
                "expert_noise": noise}
    files, per_instruction = [], {}
    for instruction in sorted({d["instruction"] for d in results}):
        good = [d for d in results if d["instruction"] == instruction and d["success"]]
        path = out / (instruction.replace(" ", "_") + "_demo.hdf5")
        _write_file(path, instruction, good, env_args)
        files.append(str(path))
        per_instruction[instruction] = {
            "attempted": sum(d["instruction"] == instruction for d in results),
            "succeeded": len(good),
        }
    succeeded = sum(d["success"] for d in results)
    summary = {
        "attempted": len(results),
        "succeeded": succeeded,
        "expert_success_rate": succeeded / len(results),
        "seconds": time.monotonic() - start,
        "workers": len(jobs),
        "files": files,
        "per_instruction": per_instruction,
        "mean_length": float(np.mean([len(d["actions"]) for d in results])),
        "env_args": env_args,
        "task": task_layout(),
    }
    write_json_atomic(out / "demo_gen.json", summary)  # written last: its presence marks finished demonstrations
    return summary


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python -m experiments.demo_gen", description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, help="output folder for the HDF5 files")
    parser.add_argument("--episodes", type=int, default=100, help="expert attempts (one seed each)")
    parser.add_argument("--seed", type=int, default=0, help="first seed")
    parser.add_argument("--workers", type=int, default=2, help="simulator processes")
    parser.add_argument(
        "--cameras", nargs="+", default=["agentview"], choices=sorted(CAMERA_KEYS), help="rendered cameras"
    )
    parser.add_argument("--image-size", type=int, default=64, help="square image side in pixels")
    parser.add_argument("--max-steps", type=int, default=80, help="expert step limit per episode")
    parser.add_argument("--blind", action="store_true", help="store black images (the blind control)")
    parser.add_argument("--noise", type=float, default=0.0,
                        help="std of the correlated perturbation of executed actions (labels stay clean)")
    args = parser.parse_args(argv)
    summary = generate_demos(
        args.out, args.episodes, args.seed, args.workers, args.cameras, args.image_size, args.max_steps, args.blind,
        args.noise,
    )
    print(json.dumps({k: v for k, v in summary.items() if k != "files"}, indent=2))
    return summary


if __name__ == "__main__":
    main()
