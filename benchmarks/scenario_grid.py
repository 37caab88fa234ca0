"""docs/scenarios.png: every scenario's initial head-camera scene, and its goal image (the
expert's final frame), one task each, in two labelled grids.

Each scenario shows its first task on one seed; images are rendered at the recording size
(120×160 by default) and scaled up without smoothing, so the figure shows what a policy sees.
    .venv/bin/python benchmarks/scenario_grid.py [--out docs/scenarios.png] [--seed 0] [--size 120x160]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

import foam
from foam.cli import parse_size
from foam.sim.registry import scenarios
from foam.sim.rollout import run_expert_episode

COLUMNS = 5
LABEL_HEIGHT = 16


def first_and_last_frames(task: str, seed: int, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, bool]:
    """(initial frame, final frame, success) of the expert's full episode on ``seed``."""
    env = foam.make(task, image_size=size, cameras=("head",))
    observation, _ = env.reset(seed=seed)
    first = observation["images"]["head"]
    last: list[np.ndarray] = [first]

    def keep_last(_observation, _action, after, _info) -> None:
        last[0] = after["images"]["head"]

    episode = run_expert_episode(env, seed, on_step=keep_last)
    env.close()
    return first, last[0], episode.success


def save_png(image: Image.Image, out: Path) -> None:
    """Write ``image`` to ``out`` whole or not at all (temp file, then rename)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    image.save(tmp, format="PNG")
    os.replace(tmp, out)
    print(f"wrote {out}")


def grid(tiles: list[tuple[str, np.ndarray]], title: str, scale: int) -> Image.Image:
    h, w = tiles[0][1].shape[:2]
    tile_w, tile_h = w * scale, h * scale + LABEL_HEIGHT
    rows = -(-len(tiles) // COLUMNS)
    image = Image.new("RGB", (COLUMNS * tile_w, LABEL_HEIGHT + rows * tile_h), "white")
    draw = ImageDraw.Draw(image)
    draw.text((4, 2), title, fill="black")
    for index, (label, frame) in enumerate(tiles):
        x, y = (index % COLUMNS) * tile_w, LABEL_HEIGHT + (index // COLUMNS) * tile_h
        draw.text((x + 4, y + 2), label, fill="black")
        image.paste(Image.fromarray(frame).resize((w * scale, h * scale), Image.NEAREST), (x, y + LABEL_HEIGHT))
    return image


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/scenarios.png")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=parse_size, default=(120, 160), help="HxW the camera renders at")
    parser.add_argument("--scale", type=int, default=2, help="pixel repeat of each tile")
    args = parser.parse_args()
    initial, goal = [], []
    for scenario in scenarios():
        if scenario.category == "unseen":
            continue
        task = scenario.tasks()[0].name
        first, last, success = first_and_last_frames(task, args.seed, args.size)
        initial.append((scenario.name, first))
        goal.append((f"{scenario.name}{'' if success else ' (expert failed)'}", last))
        print(f"{scenario.name}: {task}, expert {'succeeded' if success else 'FAILED'}", flush=True)
    top = grid(initial, f"Initial head-camera scene, first task of each scenario, seed {args.seed}", args.scale)
    bottom = grid(goal, "Goal image: the expert's final frame of the same episode", args.scale)
    figure = Image.new("RGB", (top.width, top.height + bottom.height + 8), "white")
    figure.paste(top, (0, 0))
    figure.paste(bottom, (0, top.height + 8))
    save_png(figure, Path(args.out))


if __name__ == "__main__":
    main()
