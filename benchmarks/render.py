"""Demo-task render cost on CPU: frustum culling, and the arm's collision against its visual meshes
-> benchmarks/results/render_cpu.json.

Walks noisy scripted-expert episodes of the demo task (the arm swings into and out of the 64 px front view) and
renders every frame three times, interleaved (the order rotates) so that all see the same machine load: as the task
draws it (the arm's collision meshes, culled), unculled, and with the arm's visual meshes (culled, robosuite's
look).  Reports the milliseconds per frame of each, the ratios (the figures to compare across machines), how many
culled frames were bit-identical to the unculled ones (all of them, or culling is wrong) and how many geoms were
culled per frame.

    python benchmarks/render.py [--episodes 6] [--views agentview]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import machine, write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=6, help="noisy expert episodes to walk")
    parser.add_argument("--views", nargs="+", default=["agentview"], help="demo views to render")
    parser.add_argument("--image-size", type=int, default=64, help="square render side")
    args = parser.parse_args()
    from vjepa_wam.sim.demo import DEMO_CAMERAS, DemoEnv
    from vjepa_wam.sim.worker import select_gl_backend

    os.environ.setdefault("MUJOCO_GL", select_gl_backend(sys.executable))
    env = DemoEnv(cameras=tuple(args.views), image_size=args.image_size)
    variants = (("collision", True), ("collision", False), ("visual", True))  # (arm meshes, cull)
    seconds = dict.fromkeys(variants, 0.0)
    frames = identical = 0
    culled = []
    for seed in range(args.episodes):
        for _ in env.noisy_expert_walk(seed, 0.5):
            for view in args.views:
                images = {}
                for k in range(len(variants)):
                    variant = variants[(frames + k) % len(variants)]
                    env.draw_arm(variant[0])
                    env.cull = variant[1]
                    start = time.perf_counter()
                    images[variant] = env.render(view)
                    seconds[variant] += time.perf_counter() - start
                env.draw_arm()
                env.cull = True
                culled.append(len(env._outside_view(env.sim.model.camera_name2id(DEMO_CAMERAS[view]))))
                identical += int(np.array_equal(images[variants[0]], images[variants[1]]))
                frames += 1
    env.close()
    ms = {v: round(seconds[v] / frames * 1e3, 2) for v in variants}
    payload = {
        "machine": machine(),
        "views": args.views,
        "image_size": args.image_size,
        "frames": frames,
        "identical_frames": identical,
        "ms_per_frame_culled": ms[variants[0]],
        "ms_per_frame_unculled": ms[variants[1]],
        "ms_per_frame_visual_arm": ms[variants[2]],
        "ratio_culled_to_unculled": round(seconds[variants[0]] / seconds[variants[1]], 3),
        "ratio_collision_to_visual_arm": round(seconds[variants[0]] / seconds[variants[2]], 3),
        "geoms_culled_per_frame": round(float(np.mean(culled)), 1),
        "notes": "MuJoCo EGL/llvmpipe on CPU; absolute times vary with the machine's load, the ratios less; "
                 "the task draws the arm with its collision meshes, culled",
    }
    print(payload, flush=True)
    print(write_json("render_cpu.json", payload))


if __name__ == "__main__":
    main()
