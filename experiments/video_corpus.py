"""Unlabeled simulator videos for encoder pretraining, with randomized scenes and motions, plus a labeled probe split.

Corpus episodes (seeds from ``CORPUS_SEED_OFFSET``: never a demonstration or evaluation scene) use the demo task's
robot and table, but not its layout: each randomizes, from its seed,

* the objects: the red and green cubes anywhere on the seen part of the table (not in the task's rows and cells),
  and 0-3 more boxes of random colours;
* the look: the front camera moved up to ``CAMERA_MOVE_M`` and turned up to ``CAMERA_TURN_DEG``; the light's
  intensity, direction and colour; the table tinted or patterned, the floor and walls patterned half of the time;
* the motion: the gripper chases a random waypoint for ``WAYPOINT_STEPS`` steps at a time, above the table or down
  at one of the objects (it may push them), with a random gain, gripper command and action noise.

Sensor noise and paraphrased instructions are never drawn: the corpus has no text but its captions (below).  The
front view is rendered every ``FRAME_STRIDE`` env steps (``EPISODE_STEPS`` steps: 25 frames of 64 px), so clips at
a stride of two stored frames have the demo's 4-step spacing (its clip offsets and its past frame).

Each corpus episode stores what a caption needs (``experiments.pretraining.corpus.caption``): the gripper's
position per frame and each object's colour name and position per frame; the video-text objective trains on them.

Probe episodes are the demo task's layout, start and scripted expert (with noise), in frames every 4 steps with the
labels a linear probe reads (each cube's cell, the gripper's position): ``probe`` (seeds from ``PROBE_SEED_OFFSET``)
as the task looks, ``probe_varied`` (seeds from ``PROBE_VARIED_SEED_OFFSET``) with the corpus's randomized look
(camera, light, textures) and 0-3 extra boxes away from the cubes.

Layout under ``--out`` (WebDataset tars: members ``<key>.frames.npy`` (F, H, W, 3) uint8 and ``<key>.meta.json``)::

    corpus-000000.tar ...  probe-000000.tar ...  probe_varied-000000.tar ...  manifest.json (shards with sha256)

CLI: ``python -m experiments.video_corpus --out results/pretrain/corpus --episodes 120 --probe-episodes 100``.
Finished shards are kept (a rerun resumes); ``manifest.json`` is written last.
"""

from __future__ import annotations

import argparse
import colorsys
import json
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "vjepa_wam.video_corpus/1"
CORPUS_SEED_OFFSET, PROBE_SEED_OFFSET, PROBE_VARIED_SEED_OFFSET = 5_000_000, 6_000_000, 7_000_000
EPISODE_STEPS, FRAME_STRIDE, WAYPOINT_STEPS = 48, 2, 12
PROBE_STEPS, PROBE_STRIDE = 28, 4
CAMERA_MOVE_M, CAMERA_TURN_DEG = 0.08, 8.0
OBJECT_AREA = ((-0.10, -0.25), (0.22, 0.25))  # x, y relative to the table centre: what the front camera sees
OBJECT_CLEARANCE_M = 0.07
EPISODES_PER_SHARD = 20
HUES = (
    ("red", 0.0),
    ("orange", 0.08),
    ("yellow", 0.15),
    ("green", 0.33),
    ("cyan", 0.5),
    ("blue", 0.62),
    ("purple", 0.78),
    ("pink", 0.9),
    ("red", 1.0),
)


def colour_name(rgb: Sequence[float]) -> str:
    """The basic colour word of an RGB colour in [0, 1] (by hue; grey/white/black when unsaturated)."""
    hue, saturation, value = colorsys.rgb_to_hsv(*rgb)
    if saturation < 0.25:
        return "white" if value > 0.8 else "black" if value < 0.2 else "grey"
    return min(HUES, key=lambda item: abs(item[1] - hue))[0]


def _object_positions(rng: np.random.Generator, count: int, fixed: np.ndarray | None = None) -> np.ndarray:
    """``count`` positions in ``OBJECT_AREA`` at least ``OBJECT_CLEARANCE_M`` apart, starting with ``fixed``."""
    low, high = OBJECT_AREA
    placed: list[np.ndarray] = [] if fixed is None else list(fixed)
    while len(placed) < count:
        xy = rng.uniform(low, high)
        if all(np.linalg.norm(xy - p) >= OBJECT_CLEARANCE_M for p in placed):
            placed.append(xy)
    return np.stack(placed)


def _extra_boxes(env: Any, rng: np.random.Generator) -> list[tuple[Any, str]]:
    """0-3 distractor boxes of random colours (the others stay hidden), with their colour names."""
    from vjepa_wam.sim import shift as shifts

    editor = env.editor
    editor.hide_distractors()
    boxes = []
    for box in editor.distractors[: int(rng.integers(len(editor.distractors) + 1))]:
        rgb = shifts.random_colour(rng)
        editor.colour(box, rgb)
        boxes.append((box, colour_name(rgb)))
    return boxes


def randomize_scene(env: Any, rng: np.random.Generator) -> list[tuple[Any, str]]:
    """Objects, camera, light and textures of one corpus episode; returns the visible boxes with colour names."""
    from vjepa_wam.sim.demo import TABLE_TOP_Z, TARGETS

    boxes = [(env._cube(c), c) for c in TARGETS] + _extra_boxes(env, rng)
    for (box, _), xy in zip(boxes, _object_positions(rng, len(boxes))):
        env.editor.place(box, xy, rng.uniform(0, 2 * np.pi), TABLE_TOP_Z + float(box.size[2]))
    randomize_look(env, rng)
    return boxes


def randomize_look(env: Any, rng: np.random.Generator) -> None:
    """The camera, light and textures of a corpus (or varied probe) episode."""
    from vjepa_wam.sim import shift as shifts
    from vjepa_wam.sim.demo_shift import BACKGROUND_MATERIALS, TABLE_MATERIAL

    editor = env.editor
    editor.set_camera(
        shifts.unit_vector(rng) * rng.uniform(0, CAMERA_MOVE_M),
        shifts.rotation_matrix(shifts.unit_vector(rng), np.radians(rng.uniform(0, CAMERA_TURN_DEG))),
    )
    turn = shifts.rotation_matrix(shifts.unit_vector(rng), np.radians(rng.uniform(0, 40)))
    direction = turn @ editor.light["dir"]
    direction[2] = -abs(direction[2])  # from above
    editor.set_light(
        float(np.exp(rng.uniform(np.log(0.6), np.log(1.6)))),
        direction / np.linalg.norm(direction),
        1 + rng.uniform(-0.25, 0.25, size=3),
    )
    for name in (TABLE_MATERIAL, *BACKGROUND_MATERIALS):
        editor.tint(name, None)
    if rng.uniform() < 0.5:
        editor.tint(TABLE_MATERIAL, shifts.random_colour(rng))
    else:
        editor.paint(TABLE_MATERIAL, rng)
    if rng.uniform() < 0.5:
        for name in BACKGROUND_MATERIALS:
            editor.paint(name, rng)
    env.sim.forward()


def _waypoint(env: Any, rng: np.random.Generator, boxes: list[tuple[Any, str]]) -> np.ndarray:
    from vjepa_wam.sim.demo import FLOOR_M, TABLE_TOP_Z

    if rng.uniform() < 0.4:  # down at an object
        box = boxes[int(rng.integers(len(boxes)))][0]
        xy = env.sim.data.body_xpos[env.sim.model.body_name2id(box.root_body)][:2] + rng.normal(0, 0.015, 2)
        return np.array([*xy, TABLE_TOP_Z + FLOOR_M + rng.uniform(0, 0.03)])
    low, high = OBJECT_AREA
    return np.array(
        [*rng.uniform(np.subtract(low, 0.05), np.add(high, 0.05)), TABLE_TOP_Z + FLOOR_M + rng.uniform(0, 0.2)]
    )


def _positions(env: Any, boxes: list[tuple[Any, str]]) -> list[list[float]]:
    return [env.sim.data.body_xpos[env.sim.model.body_name2id(b.root_body)][:3].round(4).tolist() for b, _ in boxes]


def corpus_episode(env: Any, seed: int) -> tuple[np.ndarray, dict[str, Any]]:
    """One randomized episode: frames (F, H, W, 3) and its meta (gripper and object positions per frame)."""
    from vjepa_wam.sim.demo import GAIN

    env.reset(seed=seed, render=False)
    rng = np.random.default_rng((seed, 41))
    boxes = randomize_scene(env, rng)
    frames, eef, objects = [], [], []
    action = np.zeros(7)
    for step in range(EPISODE_STEPS + 1):
        if step % FRAME_STRIDE == 0:
            frames.append(env.render("agentview"))
            eef.append(env.eef_position().round(4).tolist())
            objects.append(_positions(env, boxes))
        if step % WAYPOINT_STEPS == 0:
            goal, gain = _waypoint(env, rng, boxes), rng.uniform(0.4, 1.2) * GAIN
            action[6] = rng.choice((-1.0, 1.0))
        action[:3] = np.clip((goal - env.eef_position()) * gain + rng.normal(0, 0.1, 3), -1.0, 1.0)
        if env.floor_z is not None:
            action[2] = max(action[2], (env.floor_z - env.eef_position()[2]) * GAIN)
        env._env.step(action)  # the task's success and failure rules do not apply: no freezing
    meta = {
        "seed": seed,
        "eef": eef,
        "colours": [name for _, name in boxes],
        "objects": objects,
        "frame_stride": FRAME_STRIDE,
    }
    return np.stack(frames), meta


def probe_episode(env: Any, seed: int, varied: bool = False) -> tuple[np.ndarray, dict[str, Any]]:
    """One demo-task episode (noisy expert): frames every ``PROBE_STRIDE`` steps and their labels; ``varied``: with
    the corpus's randomized look and extra boxes away from the cubes."""
    from vjepa_wam.sim.demo import CELL_Y, TABLE_TOP_Z, TARGETS

    obs = env.reset(seed=seed)
    rng = np.random.default_rng((seed, 43))
    cells = {c: int(np.argmin(np.abs(np.asarray(CELL_Y) - env.cube_position(c)[1]))) for c in TARGETS}
    if varied:
        cubes = np.stack([env.cube_position(c)[:2] for c in TARGETS])
        boxes = _extra_boxes(env, rng)
        positions = _object_positions(rng, len(boxes) + 2, fixed=cubes)[2:]
        for (box, _), xy in zip(boxes, positions):
            env.editor.place(box, xy, rng.uniform(0, 2 * np.pi), TABLE_TOP_Z + float(box.size[2]))
        randomize_look(env, rng)
        obs = env.observation()
    frames, eef = [obs.images["agentview"]], [env.eef_position().round(5).tolist()]
    for step in range(1, PROBE_STEPS + 1):
        action = env.expert_action()
        action[:3] = np.clip(action[:3] + rng.normal(0, 0.5, 3), -1.0, 1.0)
        env._env.step(action)
        if step % PROBE_STRIDE == 0:
            frames.append(env.render("agentview"))
            eef.append(env.eef_position().round(5).tolist())
    return np.stack(frames), {
        "seed": seed,
        "target": env.target,
        "cells": cells,
        "eef": eef,
        "frame_stride": PROBE_STRIDE,
    }


def _records(make: Any, env: Any, seeds: Sequence[int]) -> Iterator[tuple[str, bytes]]:
    from vjepa_wam.data.shards import json_bytes, npy_bytes

    for seed in seeds:
        frames, meta = make(env, seed)
        yield f"ep{seed}.frames.npy", npy_bytes(frames)
        yield f"ep{seed}.meta.json", json_bytes(meta)


def _write_split(out: Path, prefix: str, make: Any, env: Any, seeds: Sequence[int]) -> list[dict[str, Any]]:
    from vjepa_wam.data.shards import sha256_file, write_tar_atomic

    shards = []
    for index in range(0, len(seeds), EPISODES_PER_SHARD):
        chunk = list(seeds[index : index + EPISODES_PER_SHARD])
        path = out / f"{prefix}-{index // EPISODES_PER_SHARD:06d}.tar"
        digest = sha256_file(path) if path.is_file() else write_tar_atomic(path, list(_records(make, env, chunk)))
        shards.append({"file": path.name, "sha256": digest, "episodes": len(chunk), "first_seed": chunk[0]})
        print(f"[video_corpus] {path.name}: {len(chunk)} episodes", flush=True)
    return shards


def generate(
    out_dir: str | Path,
    episodes: int = 120,
    probe_episodes: int = 100,
    image_size: int = 64,
    varied_probe_episodes: int = 80,
) -> dict:
    """Writes the corpus and probe shards (kept when already there) and ``manifest.json``; returns the manifest."""
    if min(episodes, probe_episodes, varied_probe_episodes) < 1:
        raise ValueError(
            f"episodes={episodes}, probe_episodes={probe_episodes}, varied_probe_episodes="
            f"{varied_probe_episodes}: expected >= 1 each"
        )
    from vjepa_wam.core.io import write_json_atomic
    from vjepa_wam.sim.demo import DemoEnv

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    env = DemoEnv(image_size=image_size, distractors=3, random_start=False)
    try:
        corpus = _write_split(
            out, "corpus", corpus_episode, env, range(CORPUS_SEED_OFFSET, CORPUS_SEED_OFFSET + episodes)
        )
    finally:
        env.close()
    env = DemoEnv(image_size=image_size)
    try:
        probe = _write_split(
            out, "probe", probe_episode, env, range(PROBE_SEED_OFFSET, PROBE_SEED_OFFSET + probe_episodes)
        )
    finally:
        env.close()
    env = DemoEnv(image_size=image_size, distractors=3)
    try:
        varied = _write_split(
            out,
            "probe_varied",
            lambda e, s: probe_episode(e, s, varied=True),
            env,
            range(PROBE_VARIED_SEED_OFFSET, PROBE_VARIED_SEED_OFFSET + varied_probe_episodes),
        )
    finally:
        env.close()
    manifest = {
        "format": FORMAT,
        "image_size": image_size,
        "episode_steps": EPISODE_STEPS,
        "frame_stride": FRAME_STRIDE,
        "probe_stride": PROBE_STRIDE,
        "corpus": corpus,
        "probe": probe,
        "probe_varied": varied,
        "seconds": round(time.monotonic() - start, 1),
        "date": time.strftime("%Y-%m-%d"),
    }
    write_json_atomic(out / "manifest.json", manifest)
    return manifest


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m experiments.video_corpus", description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--episodes", type=int, default=120, help="randomized corpus episodes")
    parser.add_argument("--probe-episodes", type=int, default=100, help="labeled demo-task episodes for probes")
    parser.add_argument(
        "--varied-probe-episodes", type=int, default=80, help="labeled demo-task episodes with a randomized look"
    )
    parser.add_argument("--image-size", type=int, default=64, help="square render side in pixels")
    args = parser.parse_args(argv)
    manifest = generate(args.out, args.episodes, args.probe_episodes, args.image_size, args.varied_probe_episodes)
    print(json.dumps({k: v for k, v in manifest.items() if k not in ("corpus", "probe", "probe_varied")}))
    return manifest


if __name__ == "__main__":
    try:
        main()
    except ValueError as exc:
        sys.exit(f"python -m experiments.video_corpus: error: {exc}")
