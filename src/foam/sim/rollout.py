"""Scripted-expert rollouts: one episode, and success rates over many seeds and processes."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from foam.sim.robot import ARM_DOF, ARMS, PER_ARM
from foam.workers import spawn_pool

ARM_JOINTS = np.array([ARMS.index(side) * PER_ARM + j for side in ARMS for j in range(ARM_DOF)])


@dataclass
class ExpertEpisode:
    """What one expert episode did. ``reason`` says why a failed episode failed."""

    task: str
    seed: int
    success: bool
    steps_to_success: int | None
    final_progress: int
    max_tracking_error: float
    rms_tracking_error: float
    reason: str = ""


def run_expert_episode(env, seed: int, steps: int | None = None, on_step: Callable | None = None,
                       stop_at_success: bool = False,
                       perturb: Callable[[np.ndarray], np.ndarray] | None = None) -> ExpertEpisode:
    """Roll the expert out for the env's full episode (``max_steps``), like the recorder does.

    ``stop_at_success`` ends the rollout once success has held (success and steps to success
    are the same; tracking errors then cover only the steps run): for fast reliability sweeps.

    ``on_step(observation, action, next_observation, info)`` sees every step (the recorder
    hooks in here); ``action`` there is the expert's, also when ``perturb(action)`` is what the
    env executes (recovery data: the expert's label from a state it was pushed into).
    Success means the predicate held for the hold time at some step.
    """
    from foam import expert

    observation, info = env.reset(seed=seed)
    policy = expert(env)
    steps = steps or env.unwrapped.max_steps
    errors = []
    success_step = None
    reason = ""
    for step in range(steps):
        action = policy.act(observation)
        next_observation, _, _, _, info = env.step(action if perturb is None else perturb(action))
        if on_step is not None:
            on_step(observation, action, next_observation, info)
        observation = next_observation
        errors.append(np.abs(observation["qpos"][ARM_JOINTS] - action[ARM_JOINTS]))
        if info.get("unstable"):
            reason = f"physics became unstable at step {step + 1}"
            break
        if info["success"] and success_step is None:
            success_step = step + 1
            if stop_at_success:
                break
    errors = np.array(errors)
    if success_step is None and not reason:
        reason = f"success predicate not held at the end (progress stage {info['progress']} of 4)"
    return ExpertEpisode(
        task=env.unwrapped.task.name, seed=int(seed), success=success_step is not None,
        steps_to_success=success_step, final_progress=int(info["progress"]),
        max_tracking_error=float(errors.max()), rms_tracking_error=float(np.sqrt((errors**2).mean())),
        reason="" if success_step is not None else reason)


@dataclass
class ExpertReport:
    task: str
    episodes: int
    successes: int
    success_rate: float
    max_tracking_error: float
    rms_tracking_error: float
    failures: list[dict] = field(default_factory=list)
    mean_steps_to_success: float | None = None

    def summary(self) -> dict:
        return {"task": self.task, "episodes": self.episodes, "successes": self.successes,
                "success_rate": self.success_rate, "mean_steps_to_success": self.mean_steps_to_success}


def _episodes_worker(args: tuple[str, list[int], dict, bool]) -> list[ExpertEpisode]:
    from foam import make

    task, seeds, env_options, stop_at_success = args
    env = make(task, cameras=(), **env_options)
    return [run_expert_episode(env, seed, stop_at_success=stop_at_success) for seed in seeds]


def expert_report(task: str, episodes: int, seed: int = 0, workers: int = 1, env_options: dict | None = None,
                  progress: Callable[[int], None] | None = None, stop_at_success: bool = False) -> ExpertReport:
    """Success rate of the expert on seeds ``seed .. seed + episodes - 1`` (no rendering)."""
    seeds = list(range(seed, seed + episodes))
    batches = [seeds[i:i + 5] for i in range(0, len(seeds), 5)]
    jobs = [(task, batch, env_options or {}, stop_at_success) for batch in batches]
    results: list[ExpertEpisode] = []
    if workers <= 1:
        for job in jobs:
            results += _episodes_worker(job)
            if progress:
                progress(len(job[1]))
    else:
        with spawn_pool(min(workers, os.cpu_count() or 1)) as pool:
            for job, batch in zip(jobs, pool.map(_episodes_worker, jobs)):
                results += batch
                if progress:
                    progress(len(job[1]))
    successes = sum(r.success for r in results)
    return ExpertReport(
        task=task, episodes=len(results), successes=successes, success_rate=successes / max(len(results), 1),
        max_tracking_error=max(r.max_tracking_error for r in results),
        rms_tracking_error=float(np.sqrt(np.mean([r.rms_tracking_error**2 for r in results]))),
        failures=[asdict(r) for r in results if not r.success],
        mean_steps_to_success=(float(np.mean([r.steps_to_success for r in results if r.success]))
                               if successes else None))
