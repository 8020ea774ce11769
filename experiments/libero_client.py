"""The served LIBERO evaluation's client: openpi's LIBERO example loop (``examples/libero/main.py``) against
``vjepa-wam serve``, on the same episodes as the in-process evaluation (docs/libero_cpu.md "Served evaluation").

What openpi's example does, and where it happens here:

* the simulator: LIBERO through the project's own adapter (``vjepa_wam.sim.libero.LiberoEnv``, one per task, as an
  evaluation worker builds it): the task's fixed init state ``i`` for episode ``i``, seed 7, the 10 settling steps
  with the no-op action ``[0, 0, 0, 0, 0, 0, -1]``, the suite's max steps, success = LIBERO's done flag;
* the episode loop: ``vjepa_wam.sim.base.run_episode``, the in-process evaluation's own (so the two runs differ only
  where the client does): a chunk requested every ``exec_steps`` (16 of 32; ``--replan-steps``, openpi's
  ``replan_steps``) steps, its first ``exec_steps`` actions executed,
  the gripper command binarized (``LIBERO_PROTOCOL.binarize_gripper``; openpi's example sends it on as it is);
* the observation: ``observation/image`` (agentview) and ``observation/wrist_image``, rotated 180 degrees
  (robosuite renders upside down: the adapter's ``img[::-1, ::-1]``, openpi's own), each brought to 224 px by
  :func:`resize_with_pad` (openpi-client's semantics); ``observation/state``, the end-effector position, the
  axis-angle of its quaternion and the gripper's two joint positions; ``prompt``, the task's language;
* what openpi's example does not send and this model needs: the past frame of each view (``<image key>_past``,
  4 steps before the current one, through the same 224 px path), and the episode id (``episode_id``, with
  ``reset`` on its first request), so the server draws the flow noise the in-process evaluation drew for the
  episode (``vjepa_wam.policy.EpisodeNoise``, keyed by the id, seeded by ``vjepa-wam serve --noise-seed``).

One JSON line per finished episode (the in-process records' fields, ``vjepa_wam.sim.evaluate.episode_record``),
appended and fsynced; episodes already in ``--out`` are skipped (kill and rerun: it resumes).

    python -m experiments.libero_client --port 8000 --suite libero_object --task 0 --episodes 50 --out task0.jsonl
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vjepa_wam.policy.request import PolicyRequest
from vjepa_wam.serve.client import PolicyClient
from vjepa_wam.sim.base import EpisodeSpec, list_episodes, run_episode
from vjepa_wam.sim.evaluate import episode_record
from vjepa_wam.sim.libero import LIBERO_PROTOCOL, LIBERO_SUITES, LiberoEnv
from vjepa_wam.sim.results import append_result, is_lost, latest_records, read_results


def resize_with_pad(images: np.ndarray, height: int, width: int) -> np.ndarray:
    """uint8 RGB images (..., H, W, 3) resized without distortion to (..., height, width, 3), as openpi-client's
    ``image_tools.resize_with_pad`` (tf.image.resize_with_pad by PIL): scaled by the larger of W / width and
    H / height with PIL's bilinear filter (each new side truncated to an int), pasted at (int(pad_h / 2),
    int(pad_w / 2)) into zeros; returned as they are when already that size."""
    from PIL import Image

    if images.shape[-3:-1] == (height, width):
        return images
    flat = images.reshape(-1, *images.shape[-3:])
    h, w = flat.shape[1:3]
    ratio = max(w / width, h / height)
    rh, rw = int(h / ratio), int(w / ratio)
    top, left = int((height - rh) / 2), int((width - rw) / 2)
    out = np.zeros((len(flat), height, width, flat.shape[-1]), dtype=np.uint8)
    for i, image in enumerate(flat):
        out[i, top:top + rh, left:left + rw] = Image.fromarray(image).resize((rw, rh), resample=Image.BILINEAR)
    return out.reshape(*images.shape[:-3], height, width, images.shape[-1])


class ServedEpisode:
    """The ``act`` of one episode of :func:`run_episode`: the request's frames brought to ``size`` px
    (:func:`resize_with_pad`) and sent to the server, the first request with ``reset`` (a fresh noise generator)."""

    def __init__(self, client: PolicyClient, size: int) -> None:
        self.client, self.size, self.first = client, size, True

    def __call__(self, request: PolicyRequest) -> np.ndarray:
        frames = {view: resize_with_pad(f, self.size, self.size) for view, f in request.frames.items()}
        request = request.replace(frames=frames, first=self.first)
        self.first = False
        return np.asarray(self.client.infer(request)["actions"])


def served_episodes(suite: str, task: int, episodes: int) -> list[EpisodeSpec]:
    """The in-process evaluation's episodes of one task (``RolloutEvaluation``'s listing: ids
    ``<suite>/<task:02d>/<init state:03d>``, the ids that key the per-episode noise)."""
    return list_episodes(suite, [str(task)], episodes)


def run_client(url: str, suite: str, task: int, episodes: int, out: str, image_size: int | None = None,
               max_steps: int | None = None, replan_steps: int | None = None) -> list[dict]:
    """Runs the task's episodes not yet in ``out`` against the server at ``url``; returns every record of them."""
    wanted = served_episodes(suite, task, episodes)
    done = {r["episode_id"] for r in latest_records(read_results(out)) if not is_lost(r)}
    todo = [e for e in wanted if e.episode_id not in done]
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    if todo:
        env = LiberoEnv(suite, task, image_size=image_size, max_steps=max_steps, exec_steps=replan_steps)
        try:
            with PolicyClient(url, replan_steps=env.spec.exec_steps) as client:
                for episode in todo:
                    started = time.monotonic()
                    outcome = run_episode(env, episode, ServedEpisode(client, LIBERO_PROTOCOL.model_size))
                    append_result(out, episode_record(episode, outcome.success, outcome.steps,
                                                      time.monotonic() - started, outcome.reason,
                                                      outcome.instruction, jerk=outcome.jerk))
                    print(f"{episode.episode_id}: {'success' if outcome.success else 'failure'} after "
                          f"{outcome.steps} steps", flush=True)
        finally:
            env.close()
    ids = {e.episode_id for e in wanted}
    return [r for r in latest_records(read_results(out)) if r["episode_id"] in ids]


def main(argv: Sequence[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(prog="python -m experiments.libero_client", description=__doc__.split("\n")[0])
    ap.add_argument("--port", type=int, required=True, help="the port of `vjepa-wam serve`")
    ap.add_argument("--host", default="127.0.0.1", help="the server's host")
    ap.add_argument("--suite", default="libero_object", choices=LIBERO_SUITES, help="LIBERO suite")
    ap.add_argument("--task", type=int, required=True, help="task index in the suite")
    ap.add_argument("--episodes", type=int, default=LIBERO_PROTOCOL.episodes_per_task,
                    help="episodes (init states 0..N-1)")
    ap.add_argument("--out", required=True, help="results JSONL (appended; a rerun resumes)")
    ap.add_argument("--image-size", type=int, default=None, help="render side (default: the protocol's 256)")
    ap.add_argument("--max-steps", type=int, default=None, help="policy-step limit (default: the suite's)")
    ap.add_argument("--replan-steps", type=int, default=None,
                    help="actions executed from each chunk before the next request (openpi's replan_steps; default: "
                         f"the protocol's {LIBERO_PROTOCOL.exec_steps})")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    return run_client(f"ws://{args.host}:{args.port}", args.suite, args.task, args.episodes, args.out,
                      args.image_size, args.max_steps, args.replan_steps)


if __name__ == "__main__":
    main()
