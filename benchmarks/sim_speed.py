"""Simulator speed: physics steps/s, env steps/s with the head camera, seconds per expert episode.

Prints one JSON line; each figure is the median of --repeats runs.
    .venv/bin/python benchmarks/sim_speed.py [--task open_top_drawer] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import foam  # first: it picks the GL backend (EGL without a display) before mujoco loads
import mujoco
from foam.sim.rollout import run_expert_episode


def physics_steps_per_s(task: str, steps: int) -> float:
    env = foam.make(task, cameras=())
    env.reset(seed=0)
    model, data = env.unwrapped.sim.model, env.unwrapped.sim.data
    started = time.perf_counter()
    mujoco.mj_step(model, data, nstep=steps)
    return steps / (time.perf_counter() - started)


def env_steps_per_s(task: str, size: tuple[int, int], steps: int) -> float:
    env = foam.make(task, image_size=size, cameras=("head",))
    env.reset(seed=0)
    action = env.unwrapped.sim.home_action()
    env.step(action)  # the renderer is created on the first frame
    started = time.perf_counter()
    for _ in range(steps):
        env.step(action)
    env.close()
    return steps / (time.perf_counter() - started)


def expert_episode_seconds(task: str, seed: int) -> float:
    env = foam.make(task, cameras=())
    started = time.perf_counter()
    run_expert_episode(env, seed)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="open_top_drawer")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=100, help="env steps per camera measurement")
    args = parser.parse_args()
    median = lambda f: statistics.median(f() for _ in range(args.repeats))
    result = {
        "benchmark": "sim_speed", "task": args.task, "repeats": args.repeats, "mujoco": mujoco.__version__,
        "machine": platform.processor() or platform.machine(),
        "physics_steps_per_s": round(median(lambda: physics_steps_per_s(args.task, 5000))),
        "env_steps_per_s_480x640": round(median(lambda: env_steps_per_s(args.task, (480, 640), args.steps)), 1),
        "env_steps_per_s_120x160": round(median(lambda: env_steps_per_s(args.task, (120, 160), args.steps)), 1),
        "expert_episode_s": round(median(lambda: expert_episode_seconds(args.task, 0)), 3),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
