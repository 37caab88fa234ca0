"""Control-loop timing of ``foam deploy`` on SimRobot: ticks on time and start jitter.

    .venv/bin/python benchmarks/deploy_timing.py [--task pick_left_red_block] [--rates 30 50] [--steps 150]

Deploys an untrained FoAM policy at the ``cpu`` preset (random weights, actions kept near the
home posture by its normalization stats; speed does not depend on the weights) on SimRobot, one
episode per rate, exactly as ``foam deploy`` runs it: the policy queried at the checkpoint's
period with temporal aggregation, the safety filter, one physics step and a head render per
tick. Reports per rate the share of ticks whose work fitted the period, the jitter (p50/p99 of
|interval between tick starts - period|), the median work per tick, and the loop's process CPU
time per tick (user + sys, which another job on the machine inflates far less than wall time). Torch runs 1 thread, the software
rasterizer 1 thread. Prints one JSON line. On a shared machine the wall figures include the
other jobs' load: say so when quoting them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "1")  # before the first GL context

import numpy as np  # noqa: E402
import torch  # noqa: E402

import foam  # noqa: E402
from foam.evaluate import INSTRUCTIONS_FILE  # noqa: E402
from foam.policy.config import PolicyConfig  # noqa: E402
from foam.policy.language import EMBEDDING_DIM, InstructionTable  # noqa: E402
from foam.policy.policy import FoamPolicy, NormalizationStats  # noqa: E402
from foam.robot.deploy import DeployConfig, deploy  # noqa: E402
from foam.robot.safety import SafetyConfig  # noqa: E402


def make_checkpoint(folder: Path, task: str) -> Path:
    torch.manual_seed(0)
    config = PolicyConfig.preset("foam", "cpu")
    home = tuple(foam.make(task, cameras=()).unwrapped.sim.home_action())
    stats = NormalizationStats(home, (0.05,) * 14, home, (0.05,) * 14)
    FoamPolicy(config, stats, load_backbone_weights=False).save_pretrained(folder)
    vector = np.random.default_rng(0).normal(size=EMBEDDING_DIM).astype(np.float32)
    InstructionTable({foam.get_task(task).instruction: vector / np.linalg.norm(vector)}).save(folder / INSTRUCTIONS_FILE)
    return folder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pick_left_red_block")
    parser.add_argument("--rates", type=float, nargs="+", default=[30.0, 50.0])
    parser.add_argument("--steps", type=int, default=150, help="ticks per rate")
    args = parser.parse_args()
    torch.set_num_threads(1)
    instruction = foam.get_task(args.task).instruction
    with tempfile.TemporaryDirectory() as folder:
        checkpoint = make_checkpoint(Path(folder), args.task)
        config = PolicyConfig.preset("foam", "cpu")
        env = foam.make(args.task, image_size=config.features.image_size)
        goal = env.reset(seed=0)[0]["images"]["head"]  # the timing does not depend on the goal's content
        env.close()
        rates = {}
        for hz in args.rates:
            # Overruns are what is measured here, so they never stop the episode.
            settings = DeployConfig(hz=hz, max_steps=args.steps, safety=SafetyConfig(max_overruns=args.steps))
            result = deploy(checkpoint, f"sim:{args.task}", instruction=instruction, config=settings,
                            goal_image=goal)
            timing = result.timing()
            rates[f"{hz:g}"] = {
                "ticks": timing["ticks"], "ticks_on_time": round(timing["on_time"], 4),
                "jitter_p50_ms": round(timing["jitter_p50_ms"], 3), "jitter_p99_ms": round(timing["jitter_p99_ms"], 3),
                "work_p50_ms": round(timing["work_p50_ms"], 2), "budget_ms": round(1e3 / hz, 2),
                "cpu_ms_per_tick": round(timing["cpu_ms_per_tick"], 2), "ending": result.ending,
            }
    print(json.dumps({"benchmark": "deploy_timing", "task": args.task, "robot": "sim", "preset": "cpu",
                      "image_size": list(config.features.image_size), "query_every": config.query_every,
                      "torch_threads": torch.get_num_threads(), "machine": platform.machine(),
                      "cpus": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2), "rates": rates}))


if __name__ == "__main__":
    main()
