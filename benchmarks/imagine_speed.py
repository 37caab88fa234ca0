"""Seconds per imagined goal: one 480x640 first frame in, one goal out (batch 1, fp32).

Times :meth:`generate` of a checkpoint (``--checkpoint``) or of a freshly built model of the
default small configuration (weights do not change the time): resizing the frame, encoding,
``--steps`` DDIM steps with InstructPix2Pix's three-way guidance batch, decoding. Prints one
JSON line with the median and every repeat, wall and CPU seconds.
    .venv/bin/python benchmarks/imagine_speed.py [--checkpoint DIR] [--steps 20] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--kind", default="diffusion", choices=["diffusion", "regression"])
    parser.add_argument("--space", default="latent", choices=["latent", "pixel"])
    parser.add_argument("--steps", type=int, default=None, help="sampling steps (default: the model's)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.checkpoint:
        from foam.goal.imagine.model import load_imaginer

        model = load_imaginer(args.checkpoint)
    else:
        from foam.goal.imagine.config import ImagineConfig
        from foam.goal.imagine.model import build_imaginer

        model = build_imaginer(ImagineConfig(kind=args.kind, space=args.space), ["Open the cabinet top drawer"])
        model.eval()
    frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    instruction = "Open the cabinet top drawer"
    model.generate(frame[None], [instruction], [0], args.steps)  # warm-up (allocations, kernels)
    walls, cpus = [], []
    for repeat in range(args.repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        model.generate(frame[None], [instruction], [repeat], args.steps)
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    config = model.config
    print(json.dumps({
        "benchmark": "imagine_speed", "checkpoint": args.checkpoint, "kind": config.kind,
        "space": config.space, "image_size": list(config.image_size),
        "sample_steps": args.steps or config.sample_steps, "threads": torch.get_num_threads(),
        "seconds_per_goal_median": round(statistics.median(walls), 4),
        "cpu_seconds_per_goal_median": round(statistics.median(cpus), 4),
        "seconds": [round(w, 4) for w in walls]}))


if __name__ == "__main__":
    main()
