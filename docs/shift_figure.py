"""The pictures of docs/shift.md: one PNG per shift category, the unshifted first frame beside its levels 1-3.

    MUJOCO_GL=egl python docs/shift_figure.py [--out docs/shift] [--seed 1000000] [--scale 3]

Each panel is the policy's 64 px front view of one evaluation scene (``--seed``) at reset, upscaled; its caption
is the level and the instruction the policy reads (the language shift changes only that).  The robot_init panels
show the arm's shifted start; the noise panels the frame as the shifted sensor returns it.  One simulator per
(category, level), built, reset and closed in turn.  PNGs are written atomically.
"""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from vjepa_wam.core.io import atomic_path
from vjepa_wam.sim.demo import EVAL_SEED_OFFSET, DemoEnv
from vjepa_wam.sim.shift import CATEGORIES, LEVELS

CAPTION_PX = 40
FOOTER = "2026-12-18, 2-core CPU, python docs/shift_figure.py"


def first_frame(seed: int, shift: dict | None) -> tuple[np.ndarray, str]:
    env = DemoEnv(shift=shift)
    try:
        obs = env.reset(seed=seed)
        return obs.images["agentview"], obs.instruction
    finally:
        env.close()


def panel(image: np.ndarray, title: str, instruction: str, scale: int) -> Image.Image:
    big = Image.fromarray(image).resize((image.shape[1] * scale, image.shape[0] * scale), Image.NEAREST)
    canvas = Image.new("RGB", (big.width, big.height + CAPTION_PX), "white")
    canvas.paste(big, (0, CAPTION_PX))
    lines = [title, *textwrap.wrap(f'"{instruction}"', width=max(16, big.width // 6))[:2]]
    ImageDraw.Draw(canvas).multiline_text((2, 1), "\n".join(lines), fill="black", spacing=1)
    return canvas


def category_sheet(category: str, seed: int, scale: int, unshifted: tuple[np.ndarray, str]) -> Image.Image:
    panels = [panel(unshifted[0], "unshifted", unshifted[1], scale)]
    for level in LEVELS:
        image, instruction = first_frame(seed, {"category": category, "level": level})
        panels.append(panel(image, f"{category} level {level}", instruction, scale))
    width, height = sum(p.width for p in panels) + 4 * (len(panels) - 1), panels[0].height + 14
    sheet = Image.new("RGB", (width, height), "white")
    for i, p in enumerate(panels):
        sheet.paste(p, (i * (p.width + 4), 0))
    ImageDraw.Draw(sheet).text((2, height - 12), FOOTER, fill="gray")
    return sheet


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("docs/shift"), help="folder of the PNGs")
    parser.add_argument("--seed", type=int, default=EVAL_SEED_OFFSET, help="the evaluation scene shown")
    parser.add_argument("--scale", type=int, default=3, help="pixel upscaling of the 64 px frames")
    parser.add_argument("--categories", nargs="*", default=list(CATEGORIES), help="categories to draw")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    unshifted = first_frame(args.seed, None)
    for category in args.categories:
        path = args.out / f"{category}.png"
        with atomic_path(path) as tmp:
            category_sheet(category, args.seed, args.scale, unshifted).save(tmp, format="PNG")
        print(f"{category} -> {path}")


if __name__ == "__main__":
    main()
