"""Demo-task render cost on CPU, with and without frustum culling -> benchmarks/results/render_cpu.json.

Walks noisy scripted-expert episodes of the demo task (the arm swings into and out of the 64 px front view) and
renders every frame twice, culled and not, interleaved so that both see the same machine load.  Reports the
milliseconds per frame of each, their ratio (the figure to compare across machines), how many frames were
bit-identical (all of them, or culling is wrong) and how many geoms were culled per frame.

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
    seconds = {True: 0.0, False: 0.0}
    frames = identical = 0
    culled = []
    for seed in range(args.episodes):
        for _ in env.noisy_expert_walk(seed, 0.5):
            for view in args.views:
                images = {}
                for cull in (frames % 2 == 0, frames % 2 == 1):  # alternate which one goes first
                    env.cull = cull
                    start = time.perf_counter()
                    images[cull] = env.render(view)
                    seconds[cull] += time.perf_counter() - start
                culled.append(len(env._outside_view(env.sim.model.camera_name2id(DEMO_CAMERAS[view]))))
                identical += int(np.array_equal(images[True], images[False]))
                frames += 1
    env.close()
    payload = {
        "machine": machine(),
        "views": args.views,
        "image_size": args.image_size,
        "frames": frames,
        "identical_frames": identical,
        "ms_per_frame_culled": round(seconds[True] / frames * 1e3, 2),
        "ms_per_frame_unculled": round(seconds[False] / frames * 1e3, 2),
        "ratio_culled_to_unculled": round(seconds[True] / seconds[False], 3),
        "geoms_culled_per_frame": round(float(np.mean(culled)), 1),
        "notes": "MuJoCo EGL/llvmpipe on CPU; absolute times vary with the machine's load, the ratio less",
    }
    print(payload, flush=True)
    print(write_json("render_cpu.json", payload))


if __name__ == "__main__":
    main()
