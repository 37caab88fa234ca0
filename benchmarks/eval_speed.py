"""Evaluation throughput: closed-loop rollouts per minute with 1 and 2 worker processes.

    .venv/bin/python benchmarks/eval_speed.py [--size tiny|cpu] [--trials 4] [--steps 450]

Saves an untrained checkpoint at 96x128 (``tiny``: an 8-wide ResNet and a 32-wide trunk, so
the simulator and rendering dominate; ``cpu``: the cpu preset, k = 100) to a temporary folder
and evaluates it with the oracle goal on one block task and one cabinet task. An untrained
policy never succeeds, so every rollout runs the full ``--steps``: the worst case. Timings
include starting the workers and the oracle's expert runs. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import tempfile
from pathlib import Path

import numpy as np
import torch

import foam
from foam.evaluate import INSTRUCTIONS_FILE, evaluate
from foam.policy.config import PolicyConfig, PolicyFeatures
from foam.policy.language import EMBEDDING_DIM, InstructionTable
from foam.policy.policy import FoamPolicy, NormalizationStats

TASKS = ("pick_left_red_block", "open_top_drawer")
IMAGE_SIZE = (96, 128)
TINY = dict(backbone_width=8, token_dim=32, d_model=32, n_heads=4, ffn_dim=64,
            n_encoder_layers=1, n_decoder_layers=1, latent_dim=8, n_posterior_layers=1)


def save_checkpoint(directory: Path, size: str) -> Path:
    torch.manual_seed(0)
    config = PolicyConfig.preset("foam", "cpu")
    config = dataclasses.replace(config, features=dataclasses.replace(config.features,
                                                                      image_size=IMAGE_SIZE))
    if size == "tiny":
        config = dataclasses.replace(config, features=PolicyFeatures(image_size=IMAGE_SIZE,
                                                                     chunk_size=8), **TINY)
    # Actions near the home posture, so the untrained arms stay calm.
    home = tuple(foam.make(TASKS[0], cameras=()).unwrapped.sim.home_action())
    stats = NormalizationStats(home, (0.05,) * 14, home, (0.05,) * 14)
    FoamPolicy(config, stats, load_backbone_weights=False).save_pretrained(directory)
    rng = np.random.default_rng(0)
    table = {}
    for task in foam.tasks():
        vector = rng.normal(size=EMBEDDING_DIM).astype(np.float32)
        table[task.instruction] = vector / np.linalg.norm(vector)
    InstructionTable(table).save(directory / INSTRUCTIONS_FILE)
    return directory


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=("tiny", "cpu"), default="tiny")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--steps", type=int, default=450)
    parser.add_argument("--workers", default="1,2")
    args = parser.parse_args()
    result = {"benchmark": "eval_speed", "checkpoint": args.size, "image_size": list(IMAGE_SIZE),
              "tasks": list(TASKS), "trials": args.trials, "steps": args.steps,
              "machine": platform.processor() or platform.machine()}
    with tempfile.TemporaryDirectory() as folder:
        checkpoint = save_checkpoint(Path(folder) / "checkpoint", args.size)
        for workers in (int(w) for w in args.workers.split(",")):
            run = evaluate(checkpoint, TASKS, args.trials, Path(folder) / f"out{workers}",
                           max_steps=args.steps, videos=0, workers=workers)
            steps = sum(e["steps"] for t in run.results["tasks"].values() for e in t["episodes"])
            result[f"workers{workers}_rollouts_per_min"] = round(run.rollouts_per_min, 1)
            result[f"workers{workers}_ms_per_step"] = round(1e3 * run.seconds / steps, 2)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
