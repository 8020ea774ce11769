"""How a checkpoint's chunks match its demonstrations near the release, without a rollout (docs/libero_cpu.md
"Status"; the measure of docs/experiments.md, 2026-12-24 night).

On the first ``--per-task`` demonstrations of each prompt of a converted dataset, at every ``--stride``-th frame,
the policy is asked for a chunk from the frame's own observation (the frame the model's past offset before and the
frame, the state, the prompt) with the flow started from zero noise.  The mean absolute error of the chunk's first
4 actions (those the pipeline executes) against the stored ones is reported in xyz (action units) and on the
gripper (-1 open, +1 closed: 2 is fully wrong) over three sets of frames: ``all``, the ``release`` window (6 frames
before the gripper's last opening to 2 after) and the ``carry`` (20 to 7 frames before it).  A policy that misses
the release shows as a large release-window gripper error while its carry error stays small.

    python -m experiments.libero_probe --root DATA --ckpt last.ckpt [--per-task 4] [--out probe.json]
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from experiments.libero_cpu import EXEC_STEPS as FIRST  # actions compared: those the pipeline executes per chunk


def release_frame(actions_TA: np.ndarray) -> int | None:
    """The step of the gripper's last opening (closed +1 at t - 1, open -1 at t); None if it never opens."""
    grip = actions_TA[:, -1]
    opens = np.nonzero((grip[:-1] > 0) & (grip[1:] < 0))[0]
    return int(opens[-1]) + 1 if len(opens) else None


def probe(root: str | Path, ckpt: str | Path, per_task: int = 4, stride: int = 3, batch: int = 16) -> dict:
    from vjepa_wam.data.shards import iter_episodes
    from vjepa_wam.policy.policy import WAMPolicy
    from vjepa_wam.policy.request import PolicyRequest

    policy = WAMPolicy.from_checkpoint(ckpt, noise_seed=0)
    past = policy.past_offset  # the past frame the model expects, in control steps
    seen: dict[str, int] = {}
    errors: dict[str, list[tuple[float, float]]] = {"all": [], "release": [], "carry": []}
    for ep in iter_episodes(root):
        prompt = ep.instructions[0]
        if seen.get(prompt, 0) >= per_task:
            continue
        seen[prompt] = seen.get(prompt, 0) + 1
        rel = release_frame(ep.actions)
        steps = list(range(past, len(ep.actions) - FIRST, stride))
        requests = [PolicyRequest(frames={v: np.stack([ep.frames[v][k - past], ep.frames[v][k]]) for v in ep.frames},
                                  state=ep.state[k].astype(np.float32), instruction=prompt, episode_id=f"probe/{k}",
                                  noise=np.zeros((policy.chunk, policy.action_dim), np.float32)) for k in steps]
        chunks = [np.asarray(c) for i in range(0, len(requests), batch) for c in policy.act(requests[i:i + batch])]
        for k, chunk in zip(steps, chunks):
            label = ep.actions[k:k + FIRST]
            err = (float(np.abs(chunk[:FIRST, :3] - label[:, :3]).mean()),
                   float(np.abs(chunk[:FIRST, -1] - label[:, -1]).mean()))
            errors["all"].append(err)
            if rel is not None and rel - 6 <= k <= rel + 2:
                errors["release"].append(err)
            if rel is not None and rel - 20 <= k < rel - 6:
                errors["carry"].append(err)
    out = {"root": str(root), "ckpt": str(ckpt), "demonstrations": seen}
    for name, rows in errors.items():
        out[name] = {"frames": len(rows), "xyz": round(float(np.mean([r[0] for r in rows])), 4) if rows else None,
                     "gripper": round(float(np.mean([r[1] for r in rows])), 4) if rows else None}
    return out


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", required=True, help="a converted dataset (vjepa-wam-prep libero-hdf5)")
    p.add_argument("--ckpt", required=True, help="a world-action checkpoint")
    p.add_argument("--per-task", type=int, default=4, help="demonstrations per prompt")
    p.add_argument("--stride", type=int, default=3, help="every this many frames")
    p.add_argument("--out", help="write the JSON here (else stdout only)")
    a = p.parse_args(argv)
    for flag, value in (("--per-task", a.per_task), ("--stride", a.stride)):
        if value < 1:
            p.error(f"{flag} {value}: must be at least 1")
    result = probe(a.root, a.ckpt, a.per_task, a.stride)
    if a.out:
        from vjepa_wam.core.io import write_json_atomic

        write_json_atomic(a.out, result)
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
