"""The README's rollout picture: frames of the videos a rollout directory holds, one row per episode.

    python docs/rollout_figure.py results/demo/runs/demo/version_1/rollouts/0 docs/demo_rollout.png [--frames 8]

Reads ``videos/*.mp4`` (written by the rollout evaluation) and ``episodes.jsonl`` (for each row's caption: episode,
instruction, outcome, steps), and writes a PNG atomically.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import av
import numpy as np
from PIL import Image, ImageDraw

from vjepa_wam.core.io import atomic_path

CAPTION_PX = 14


def video_frames(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as container:
        return [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("rollouts", type=Path, help="a rollout directory (episodes.jsonl, videos/)")
    parser.add_argument("out", type=Path, help="PNG to write")
    parser.add_argument("--frames", type=int, default=8, help="frames per episode, evenly spaced")
    parser.add_argument("--scale", type=int, default=2, help="pixel upscaling of the frames")
    args = parser.parse_args()
    records = {r["episode_id"].replace("/", "_"): r for r in map(json.loads, (args.rollouts / "episodes.jsonl").open())}
    videos = sorted((args.rollouts / "videos").glob("*.mp4"))
    if not videos:
        raise SystemExit(f"{args.rollouts / 'videos'}: no .mp4 videos")
    rows = []
    for path in videos:
        frames = video_frames(path)
        picks = np.linspace(0, len(frames) - 1, args.frames).round().astype(int)
        strip = np.concatenate([frames[i] for i in picks], axis=1).repeat(args.scale, 0).repeat(args.scale, 1)
        record = records.get(path.stem)
        caption = path.stem if record is None else (
            f"{record['episode_id']}: {record.get('instruction', record['task'])} - "
            f"{'success' if record['success'] else 'failure'} after {record['steps']} steps")
        canvas = Image.new("RGB", (strip.shape[1], strip.shape[0] + CAPTION_PX), "white")
        canvas.paste(Image.fromarray(strip), (0, CAPTION_PX))
        ImageDraw.Draw(canvas).text((2, 1), caption, fill="black")
        rows.append(canvas)
    sheet = Image.new("RGB", (max(r.width for r in rows), sum(r.height for r in rows)), "white")
    y = 0
    for row in rows:
        sheet.paste(row, (0, y))
        y += row.height
    with atomic_path(args.out) as tmp:
        sheet.save(tmp, format="PNG")
    print(f"{len(rows)} episodes -> {args.out}")


if __name__ == "__main__":
    main()
