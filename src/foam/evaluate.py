"""Closed-loop evaluation: a checkpoint rolled out in the simulator, results as in Table I.

``evaluate(checkpoint, tasks, trials, out_dir, ...)`` runs ``trials`` episodes of every task
with the policy in the loop (batch 1, no gradients, optional bf16 autocast), queried every
``query_every`` steps and blended by online temporal aggregation (policy spec section 4); one
rollout is ``foam.rollout.Roller.run``, this module plans them and runs them over processes. It
writes into ``out_dir``:

- ``results.json``: per-task success with 95% Wilson intervals, per-category means, each
  episode's seed and outcome (why a failure failed), and the config that produced it;
- ``results.md``: the paper's Table I row, one row per task, the config;
- ``results.png``: success per category with the intervals;
- ``videos/``: the first ``videos`` rollouts as mp4, camera view beside the goal image.

With a disturbance the files are named ``results_<disturbance>.*`` so a disturbed run never
overwrites the undisturbed one in the same folder.

Seeds. Trial ``i`` of every task runs seed ``EVAL_SEED_BASE + seed + i``. Recording uses
``seed + i + attempt * 100_003`` with small base seeds (at most about a million for 10
attempts), so evaluation never starts from a recorded initial state. An episode depends only
on its task, its seed and the settings, never on the number of workers or on which other
episodes ran: the same command gives the same results.json byte for byte.

Failures. An episode whose physics becomes unstable, or whose rollout raises (a policy
emitting NaN, say), is recorded as a failure with its reason, and the evaluation goes on.

Parallelism. ``workers`` processes (started with spawn, so no worker inherits the parent's
torch threads or GL context), each loading the policy once and running ``threads`` torch
threads and as many software-rasterizer threads (1 by default: on a small machine processes
scale better than threads).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from foam.errors import CHECKPOINT_FIX, InputFileError, reading
from foam.goal.providers import GoalProvider, NoGoal, make_goal_provider
from foam.rollout import (
    INSTRUCTIONS_FILE,
    VIDEO_FOLDER,
    EpisodeJob,
    Roller,
    RolloutSettings,
    load_instructions,
)
from foam.sim.disturbance import Disturbance, make_disturbance
from foam.workers import spawn_pool

logger = logging.getLogger(__name__)

__all__ = [
    "EVAL_SEED_BASE",
    "INSTRUCTIONS_FILE",
    "EpisodeJob",
    "Evaluation",
    "checkpoint_step",
    "episode_seeds",
    "evaluate",
    "policy_runner",
    "resolve_checkpoint",
]

EVAL_SEED_BASE = 10_000_000


# --- inputs ---------------------------------------------------------------------------------

def recorded_image_size(checkpoint: Path) -> tuple[int, int] | None:
    """The size the training episodes were recorded at (``dataset.json``), None if unknown.

    Rendering at it and resizing as the dataset did shows the policy the frames it trained on.
    """
    from foam.train_io import DATASET_FILE

    path = checkpoint / DATASET_FILE
    if not path.is_file():
        return None
    with reading(path, CHECKPOINT_FIX):
        height, width = json.loads(path.read_text())["image_size"]
        return int(height), int(width)


def checkpoint_step(checkpoint: Path) -> int | None:
    """The training step of a checkpoint folder, None when its name is not one (the trainer
    names each folder by its step, e.g. ``002500``)."""
    return int(checkpoint.name) if checkpoint.name.isdigit() else None


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint folder from itself or from a training folder (its ``checkpoints/last``).

    ``last`` may be a link to the newest ``checkpoints/<step>`` folder, or a file holding that
    folder's name (for file systems without links).
    """
    path = Path(path)
    if (path / "config.json").is_file():
        return path
    last = path / "checkpoints" / "last"
    if last.is_dir():
        return last.resolve()
    if last.is_symlink():  # a link whose step folder is gone
        raise InputFileError(last, f"points to {os.readlink(last)}, which does not exist",
                             "point it at an existing step folder (ln -sfn STEP "
                             f"{last}) or pick a checkpoint folder")
    if last.is_file():
        with reading(last, "point it at an existing step folder or pick a checkpoint folder"):
            target = path / "checkpoints" / last.read_text().strip()
        if (target / "config.json").is_file():
            return target
        raise FileNotFoundError(f"{last} names {target}, which is not a checkpoint folder; write "
                                "an existing step folder's name into it or pick a checkpoint folder")
    raise FileNotFoundError(f"{path} is neither a checkpoint folder (config.json, "
                            "model.safetensors, stats.json) nor a training folder with "
                            "checkpoints/last")


def episode_seeds(seed: int, trials: int) -> list[int]:
    """The seeds of trials 0..trials-1 (the same for every task)."""
    if seed < 0 or trials < 1:
        raise ValueError(f"need seed >= 0 and trials >= 1, got seed={seed}, trials={trials}")
    return [EVAL_SEED_BASE + seed + trial for trial in range(trials)]


def _plan_jobs(tasks: Sequence[str], seeds: Sequence[int], videos: int) -> list[EpisodeJob]:
    """Trial-major order, so the first ``videos`` jobs spread over the tasks."""
    jobs = []
    for trial, seed in enumerate(seeds):
        for task in tasks:
            jobs.append(EpisodeJob(task, trial, seed, video=len(jobs) < videos))
    return jobs


@contextlib.contextmanager
def _torch_threads(count: int) -> Iterator[None]:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def policy_runner(checkpoint: str | Path, *, agg_range: int = 100, agg_lambda: float = 0.01,
                  query_every: int | None = None, render_size: tuple[int, int] | None = None,
                  bf16: bool = False, device: str = "cpu") -> Roller:
    """The evaluator's policy in the loop for other loops (``foam deploy``): the loaded policy,
    its instruction table and temporal aggregator, ``episode_inputs(instruction, goal)`` and
    ``predict(observation, inputs)``; the same frames and actions as an evaluation rollout."""
    from foam.policy.policy import check_checkpoint

    checkpoint = resolve_checkpoint(checkpoint)
    config = check_checkpoint(checkpoint)
    settings = RolloutSettings(
        checkpoint=checkpoint, goal=NoGoal(), disturbance=None, agg_range=agg_range,
        agg_lambda=agg_lambda, query_every=config.query_every if query_every is None else query_every,
        max_steps=1, render_size=render_size or recorded_image_size(checkpoint), bf16=bf16,
        device=device, threads=1, video_dir=None, video_suffix="")
    return Roller(settings)


_WORKER: Roller | None = None


def _init_worker(settings: RolloutSettings) -> None:
    # Mesa's software rasterizer (llvmpipe) starts one thread per core in every process; with
    # one worker per core those oversubscribe the machine and halve throughput (measured:
    # 2 workers at 96x128, 8.3 rollouts/min with them, 17.0 with one thread each). Set before
    # the worker's first GL context; an explicit LP_NUM_THREADS wins.
    os.environ.setdefault("LP_NUM_THREADS", str(settings.threads))
    import torch

    global _WORKER
    torch.set_num_threads(settings.threads)
    _WORKER = Roller(settings)


def _run_in_worker(job: EpisodeJob) -> dict[str, Any]:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(job)


def _run_jobs(settings: RolloutSettings, jobs: list[EpisodeJob], workers: int,
              progress: Callable[[dict[str, Any]], None] | None) -> list[dict[str, Any]]:
    records = []
    if workers <= 1:
        with _torch_threads(settings.threads):
            roller = Roller(settings)
            try:
                for job in jobs:
                    records.append(roller.run(job))
                    if progress:
                        progress(records[-1])
            finally:
                roller.close()
        return records
    with spawn_pool(workers, _init_worker, (settings,)) as pool:
        futures = [pool.submit(_run_in_worker, job) for job in jobs]
        try:
            for future in as_completed(futures):
                records.append(future.result())
                if progress:
                    progress(records[-1])
        except BrokenProcessPool as error:
            raise RuntimeError("an evaluation worker died (its traceback is above); with "
                               "workers=1 the evaluation runs in this process") from error
    return records


# --- the evaluation -------------------------------------------------------------------------

@dataclass
class Evaluation:
    """What ``evaluate`` produced: the results object and where it was written.

    ``to_dict()`` is the results.json object; timings stay out of it, so that the same
    command writes the same file.
    """

    results: dict[str, Any]
    out_dir: Path
    results_json: Path
    results_md: Path
    plot: Path
    videos: list[Path] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def rollouts(self) -> int:
        return sum(entry["trials"] for entry in self.results["tasks"].values())

    @property
    def rollouts_per_min(self) -> float:
        return 60.0 * self.rollouts / self.seconds if self.seconds > 0 else math.inf

    def to_dict(self) -> dict[str, Any]:
        return self.results

    def summary(self) -> str:
        """A few lines for the command line: overall and per-task success, the files."""
        from foam.report import run_label

        lines = [f"{run_label(self.results['config'])}:"]
        for group, entry in self.results["overall"].items():
            low, high = entry["ci95"]
            lines.append(f"{group}: {entry['success_rate']:.1%} [{low:.1%}, {high:.1%}] over "
                         f"{entry['tasks']} task(s), {entry['trials']} rollouts")
        for name, entry in self.results["tasks"].items():
            lines.append(f"  {name}: {entry['successes']}/{entry['trials']}")
        lines.append(f"{self.rollouts} rollouts in {self.seconds:.0f} s "
                     f"({self.rollouts_per_min:.1f}/min)")
        written = (self.results_json, self.results_md, self.plot, *self.videos)
        lines += [f"wrote {path}" for path in written]
        return "\n".join(lines)


def evaluate(
    checkpoint: str | Path,
    tasks: Sequence[str],
    trials: int,
    out_dir: str | Path,
    *,
    goal: str | GoalProvider = "oracle",
    goal_source: str | Path | None = None,
    agg_range: int = 100,
    agg_lambda: float = 0.01,
    query_every: int | None = None,
    seed: int = 0,
    workers: int = 1,
    videos: int = 4,
    disturbance: str | Disturbance | None = None,
    max_steps: int = 450,
    render_size: tuple[int, int] | None = None,
    bf16: bool = False,
    device: str = "cpu",
    threads: int = 1,
    progress: Callable[[dict[str, Any]], None] | None = None,
    done: Sequence[Mapping[str, Any]] = (),
) -> Evaluation:
    """Roll the checkpoint out on ``tasks`` and write results.json, results.md, a plot, videos.

    Args:
        checkpoint: a checkpoint folder or a training folder (its ``checkpoints/last``).
        tasks: task names, scenario names, categories or ``all`` (as ``foam tasks``).
        trials: episodes per task.
        out_dir: where the results go (created).
        goal: goal provider: "oracle", "none", "recorded", "generated" or an instance. A
            policy without a goal input ignores it (its results say goal "none").
        goal_source: the episodes of ``recorded`` or the model of ``generated``.
        agg_range, agg_lambda, query_every: temporal aggregation (r, lambda) and query period;
            query_every None takes the checkpoint's (``PolicyConfig.query_every``).
        seed: trial ``i`` runs seed ``EVAL_SEED_BASE + seed + i``.
        workers: processes rolling out in parallel.
        videos: how many rollouts to save as mp4 (spread over tasks first).
        disturbance: None, "distractor", "snatch" or an instance (``foam.sim.disturbance``).
        max_steps: the episode's step limit (450, as recorded).
        render_size: (H, W) the cameras render at before frames are resized to the policy's
            input size; None takes the size the training episodes were recorded at (the
            checkpoint's dataset.json), so frames are resized exactly as in training, or the
            policy's input size for checkpoints without that file.
        bf16: run the policy under bf16 autocast.
        device: torch device of the policy.
        threads: torch threads per worker.
        progress: called with each finished episode's record.
        done: records an interrupted run of this same evaluation finished (as ``progress``
            got them): those rollouts are not run again, and the results equal an
            uninterrupted run's, since each rollout depends only on its task, seed and settings.
    """
    from foam import __version__
    from foam.policy.policy import check_checkpoint
    from foam.report import build_results, plot_category_bars, write_results
    from foam.sim.registry import select_tasks, tasks as all_tasks

    if workers < 1 or threads < 1 or videos < 0 or max_steps < 1:
        raise ValueError(f"need workers >= 1, threads >= 1, videos >= 0 and max_steps >= 1; "
                         f"got workers={workers}, threads={threads}, videos={videos}, "
                         f"max_steps={max_steps}")
    checkpoint = resolve_checkpoint(checkpoint)
    # Every file of the checkpoint is checked here, before any output or worker exists: a
    # damaged one is one error naming it, not a traceback from each worker.
    config = check_checkpoint(checkpoint)
    if config.uses_language:
        load_instructions(checkpoint)
    if render_size is None:
        render_size = recorded_image_size(checkpoint)
    if query_every is None:
        query_every = config.query_every
    specs = select_tasks(list(tasks))
    if not specs:
        raise ValueError("no tasks to evaluate")
    names = [spec.name for spec in specs]
    seeds = episode_seeds(seed, trials)

    provider = make_goal_provider(goal, goal_source)
    if not config.goal_image and not isinstance(provider, NoGoal):
        logger.info("policy %r takes no goal image: goal provider %r is not used",
                    config.policy, provider.name)
        provider = NoGoal()
    if config.goal_image and isinstance(provider, NoGoal):
        raise ValueError(f"policy {config.policy!r} is goal-conditioned: choose a goal "
                         "provider other than 'none'")
    provider.check(names)
    disturbance = make_disturbance(disturbance)
    if disturbance is not None:
        _check_disturbance(disturbance, names)
    # Validate the aggregation settings here, not once per worker.
    from foam.policy.aggregation import TemporalAggregator

    features = config.features
    TemporalAggregator(features.chunk_size, features.action_dim, agg_range, agg_lambda,
                       query_every)

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = "" if disturbance is None else f"_{disturbance.name}"
    settings = RolloutSettings(
        checkpoint=checkpoint, goal=provider, disturbance=disturbance, agg_range=agg_range,
        agg_lambda=agg_lambda, query_every=query_every, max_steps=max_steps,
        render_size=None if render_size is None else (int(render_size[0]), int(render_size[1])),
        bf16=bf16, device=device, threads=threads,
        video_dir=out_dir / VIDEO_FOLDER if videos else None, video_suffix=suffix)
    jobs = _plan_jobs(names, seeds, videos)
    finished = {(record["task"], record["seed"]): dict(record) for record in done}
    if finished.keys() - {(job.task, job.seed) for job in jobs}:
        raise ValueError("done holds episodes this evaluation does not plan: "
                         f"{sorted(finished.keys() - {(job.task, job.seed) for job in jobs})[:3]}")
    jobs = [job for job in jobs if (job.task, job.seed) not in finished]

    started = time.perf_counter()
    records = [*finished.values(), *(_run_jobs(settings, jobs, min(workers, len(jobs)), progress)
                                     if jobs else [])]
    seconds = time.perf_counter() - started

    run_config = {
        "checkpoint": str(checkpoint),
        "policy": config.policy,
        "step": checkpoint_step(checkpoint),
        "image_size": list(config.features.image_size),
        "cameras": list(config.features.cameras),
        "chunk_size": config.features.chunk_size,
        "render_size": list(settings.render_size or config.features.image_size),
        "goal": provider.to_dict(),
        "agg_range": agg_range,
        "agg_lambda": agg_lambda,
        "query_every": query_every,
        "seed": seed,
        "seed_base": EVAL_SEED_BASE,
        "seeds": f"trial i of every task runs seed {EVAL_SEED_BASE} + {seed} + i",
        "trials": trials,
        "tasks": names,
        "max_steps": max_steps,
        "disturbance": None if disturbance is None else disturbance.to_dict(),
        "bf16": bf16,
        "device": device,
        "workers": workers,
        "threads_per_worker": threads,
        "foam_version": __version__,
    }
    categories = {spec.name: spec.category for spec in all_tasks()}
    results = build_results(records, categories, run_config)
    stem = f"results{suffix}"
    json_path, md_path = write_results(results, out_dir, stem=stem)
    plot = plot_category_bars(results, out_dir / f"{stem}.png")
    video_paths = sorted(out_dir / r["video"] for r in records if r.get("video"))
    return Evaluation(results=results, out_dir=out_dir, results_json=json_path, results_md=md_path,
                      plot=plot, videos=video_paths, seconds=seconds)


def _check_disturbance(disturbance: Disturbance, tasks: Sequence[str]) -> None:
    """Fail before any rollout when a task cannot be disturbed this way (models only)."""
    from foam.sim.env import FoamEnv
    from foam.sim.registry import get_scenario, get_task

    for task in tasks:
        scene = disturbance.scene(get_scenario(get_task(task).scenario).scene)
        env = FoamEnv(task, cameras=(), scene=scene)
        try:
            disturbance.check(env)
        finally:
            env.close()

