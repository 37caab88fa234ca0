"""docs/goal_difference.png: what a policy trained with ``features.goal_difference`` is given
as its goal, next to the first head frame and the goal image it is made from.

One seen and two unseen Pick Color Blocks tasks on one seed, each rendered at the recording
size, cropped and resized as the cpu recipe does (table crop, 80×160), and scaled up without
smoothing. The difference is gray wherever the task leaves the scene alone; the block the
task takes shows as the table's colour minus the block's.
    .venv/bin/python benchmarks/goal_difference_figure.py [--out docs/goal_difference.png] [--seed 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

from foam.cli import parse_size
from foam.data.dataset import camera_view, goal_difference

from scenario_grid import first_and_last_frames, save_png

TASKS = ("pick_left_blue_block", "pick_left_black_block", "pick_right_purple_block")
CROP = (0.1666667, 0.125, 0.5, 0.75)
INPUT_SIZE = (80, 160)
COLUMNS = ("first head frame", "goal image (the expert's last frame)", "goal_difference: the policy's goal input")
LABEL_HEIGHT, PAD = 16, 6


def policy_views(task: str, seed: int, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first frame, goal, difference) as the policy sees them, uint8 (h, w, 3)."""
    first, goal, success = first_and_last_frames(task, seed, size)
    if not success:
        raise SystemExit(f"the expert failed {task} on seed {seed}: pick another --seed")
    first, goal = (camera_view(frame[None], "head", INPUT_SIZE, CROP)[0] for frame in (first, goal))
    pixels = [torch.from_numpy(frame).permute(2, 0, 1).float() / 255 for frame in (goal, first)]
    difference = goal_difference(*pixels).permute(1, 2, 0).mul(255).round().to(torch.uint8).numpy()
    return first, goal, difference


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/goal_difference.png")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=parse_size, default=(240, 320), help="HxW the camera renders at")
    parser.add_argument("--scale", type=int, default=3, help="pixel repeat of each tile")
    args = parser.parse_args()
    torch.set_num_threads(1)
    tile_h, tile_w = INPUT_SIZE[0] * args.scale, INPUT_SIZE[1] * args.scale
    row_h = LABEL_HEIGHT + tile_h + PAD
    figure = Image.new("RGB", (3 * tile_w + 4 * PAD, LABEL_HEIGHT + len(TASKS) * row_h + PAD), "white")
    draw = ImageDraw.Draw(figure)
    for column, title in enumerate(COLUMNS):
        draw.text((PAD + column * (tile_w + PAD), 2), title, fill="black")
    for row, task in enumerate(TASKS):
        y = LABEL_HEIGHT + row * row_h
        seen = "unseen" if ("black" in task or "purple" in task) else "seen"
        draw.text((PAD, y + 2), f"{seen}: {task}, seed {args.seed}", fill="black")
        for column, view in enumerate(policy_views(task, args.seed, args.size)):
            tile = Image.fromarray(view).resize((tile_w, tile_h), Image.NEAREST)
            figure.paste(tile, (PAD + column * (tile_w + PAD), y + LABEL_HEIGHT))
        print(f"{task}: done", flush=True)
    save_png(figure, Path(args.out))


if __name__ == "__main__":
    main()
