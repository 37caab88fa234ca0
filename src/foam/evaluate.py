"""Closed-loop evaluation: a checkpoint rolled out in the simulator, results as in Table I.

``evaluate(checkpoint, tasks, trials, out_dir, ...)`` runs ``trials`` episodes of every task
with the policy in the loop (batch 1, no gradients, optional bf16 autocast), queried every
``query_every`` steps and blended by online temporal aggregation (policy spec section 4). It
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
import multiprocessing
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from foam.data.episode import GOAL_CAMERA
from foam.errors import CHECKPOINT_FIX, InputFileError, reading
from foam.goal.providers import GoalProvider, NoGoal, make_goal_provider
from foam.sim.disturbance import Disturbance, make_disturbance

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
# The instruction table inside a checkpoint folder (written by the trainer with
# InstructionTable.save); without it instructions are embedded on the fly.
INSTRUCTIONS_FILE = "instructions.safetensors"
# Disturbance randomness is drawn from (episode seed, this stream), apart from the env's own.
DISTURBANCE_STREAM = 0xD157
VIDEO_FOLDER = "videos"
VIDEO_MIN_HEIGHT = 240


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


@dataclass(frozen=True)
class EpisodeJob:
    """One rollout: ``trial`` of ``task`` from ``seed``; ``video`` records it as mp4."""

    task: str
    trial: int
    seed: int
    video: bool = False


def _plan_jobs(tasks: Sequence[str], seeds: Sequence[int], videos: int) -> list[EpisodeJob]:
    """Trial-major order, so the first ``videos`` jobs spread over the tasks."""
    jobs = []
    for trial, seed in enumerate(seeds):
        for task in tasks:
            jobs.append(EpisodeJob(task, trial, seed, video=len(jobs) < videos))
    return jobs


@dataclass(frozen=True)
class _Settings:
    """What every worker needs (picklable)."""

    checkpoint: Path
    goal: GoalProvider
    disturbance: Disturbance | None
    agg_range: int
    agg_lambda: float
    query_every: int
    max_steps: int
    render_size: tuple[int, int] | None
    bf16: bool
    device: str
    threads: int
    video_dir: Path | None
    video_suffix: str


@contextlib.contextmanager
def _torch_threads(count: int) -> Iterator[None]:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _load_instructions(checkpoint: Path):
    from foam.policy.language import InstructionTable

    path = checkpoint / INSTRUCTIONS_FILE
    if path.is_file():
        return InstructionTable.load(path)
    logger.info("%s has no %s: instructions are embedded on the fly", checkpoint, INSTRUCTIONS_FILE)
    return InstructionTable()  # embeds each instruction on first lookup


# --- rollouts -------------------------------------------------------------------------------

class _Roller:
    """One process's policy, envs and goal provider; ``run(job)`` is one episode's record."""

    def __init__(self, settings: _Settings):
        import torch

        from foam.policy.aggregation import TemporalAggregator
        from foam.policy.policy import FoamPolicy
        from foam.runtime import keep_freed_memory

        keep_freed_memory()
        self.settings = settings
        self.torch = torch
        self.device = torch.device(settings.device)
        self.policy = FoamPolicy.from_pretrained(settings.checkpoint, device=self.device).eval()
        if settings.bf16:
            self.policy.cast_matmul_weights(torch.bfloat16)  # same actions, no per-query casts
        config = self.policy.config
        self.features = config.features
        self.render_size = settings.render_size or self.features.image_size
        self.uses_goal = config.goal_image
        self.goal = settings.goal if self.uses_goal else NoGoal()
        self.instructions = (_load_instructions(settings.checkpoint) if config.uses_language
                             else None)
        self.aggregator = TemporalAggregator(
            self.features.chunk_size, self.features.action_dim, settings.agg_range,
            settings.agg_lambda, settings.query_every)
        self.envs: dict[str, Any] = {}

    def env(self, task: str):
        if task not in self.envs:
            from foam.sim.env import FoamEnv
            from foam.sim.registry import get_scenario, get_task

            scene = get_scenario(get_task(task).scenario).scene
            if self.settings.disturbance is not None:
                scene = self.settings.disturbance.scene(scene)
            self.envs[task] = FoamEnv(task, image_size=self.render_size,
                                      cameras=self.features.cameras,
                                      max_steps=self.settings.max_steps, scene=scene)
        return self.envs[task]

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.goal.close()

    # The policy's view of an observation: frames resized exactly as training resized them.
    def _pixels(self, frame: np.ndarray, camera: str = GOAL_CAMERA):
        from foam.data.dataset import camera_view

        resized = camera_view(frame[None], camera, self.features.image_size, self.features.crop)[0]
        return self.torch.from_numpy(resized).permute(2, 0, 1).float().div_(255.0)

    def _autocast(self):
        if self.settings.bf16:
            return self.torch.autocast(self.device.type, dtype=self.torch.bfloat16)
        return contextlib.nullcontext()

    def episode_inputs(self, instruction: str, goal: np.ndarray | None) -> dict[str, Any]:
        """What stays fixed for a rollout: the instruction embedding and the encoded goal."""
        inputs = {}
        if self.instructions is not None:
            embedding = np.asarray(self.instructions[instruction], dtype=np.float32)
            inputs["instruction_embedding"] = self.torch.from_numpy(embedding)[None].to(self.device)
        if self.uses_goal:
            goal_batch = {**inputs, "goal_image": self._pixels(goal)[None].to(self.device)}
            with self.torch.inference_mode(), self._autocast():
                inputs["goal_tokens"] = self.policy.encode_goal(goal_batch)
        return inputs

    def predict(self, observation: dict[str, Any], inputs: dict[str, Any]) -> np.ndarray:
        torch = self.torch
        frames = observation["images"]
        images = torch.stack([self._pixels(frames[camera], camera)
                              for camera in self.features.cameras])
        batch = {"images": images[None].to(self.device),
                 "qpos": torch.from_numpy(observation["qpos"])[None].to(self.device)}
        if "instruction_embedding" in inputs:
            batch["instruction_embedding"] = inputs["instruction_embedding"]
        with torch.inference_mode(), self._autocast():
            chunk = self.policy.predict_chunk(batch, goal_tokens=inputs.get("goal_tokens"))
        return chunk[0].cpu().numpy()

    def _frame(self, observation, goal, instruction: str, step: int, success: bool) -> np.ndarray:
        from foam.video import compose_rollout_frame

        camera = "head" if "head" in self.features.cameras else self.features.cameras[0]
        view = observation["images"][camera]
        # Small renders (96x128 policies) are enlarged by whole pixels so the text stays legible.
        scale = -(-VIDEO_MIN_HEIGHT // view.shape[0])
        if scale > 1:
            if goal is not None and goal.shape == view.shape:
                goal = goal.repeat(scale, axis=0).repeat(scale, axis=1)
            view = view.repeat(scale, axis=0).repeat(scale, axis=1)
        return compose_rollout_frame(view, goal, instruction, step, success)

    def run(self, job: EpisodeJob) -> dict[str, Any]:
        from foam.video import VideoWriter

        record: dict[str, Any] = {
            "task": job.task, "seed": job.seed, "success": False, "trial": job.trial, "steps": 0,
            "steps_to_success": None, "final_progress": 0, "max_progress": 0, "reason": "",
        }
        writer = None
        if job.video and self.settings.video_dir is not None:
            name = f"{job.task}_seed{job.seed}{self.settings.video_suffix}.mp4"
            writer = VideoWriter(self.settings.video_dir / name)
        try:
            self._rollout(job, record, writer)
        except InputFileError:  # a damaged input (a goal episode) fails every later rollout too
            if writer is not None:
                writer.discard()
            raise
        except Exception as error:  # a crashed rollout is a failed episode; the run goes on
            record["success"] = False
            record["reason"] = (f"rollout raised {type(error).__name__} at step "
                                f"{record['steps']}: {error}")
            logger.warning("%s seed %d: %s", job.task, job.seed, record["reason"], exc_info=True)
        if writer is not None:
            if writer.frames_written:
                record["video"] = f"{VIDEO_FOLDER}/{writer.close().name}"
            else:
                writer.discard()
        return record

    def _rollout(self, job: EpisodeJob, record: dict[str, Any], writer) -> None:
        settings = self.settings
        env = self.env(job.task)
        observation, info = env.reset(seed=job.seed)
        instruction = env.unwrapped.task.instruction
        goal = self.goal.goal_for(env, job.seed)
        record.update(self.goal.episode_info(env, job.seed))
        if self.uses_goal and goal is None:
            raise ValueError(f"goal provider {self.goal.name!r} gave no goal image for a "
                             "goal-conditioned policy")
        inputs = self.episode_inputs(instruction, goal)
        disturbance = None
        if settings.disturbance is not None:
            rng = np.random.default_rng([job.seed, DISTURBANCE_STREAM])
            disturbance = settings.disturbance.start(env, rng)
        self.aggregator.reset()
        if writer is not None:
            writer.write(self._frame(observation, goal, instruction, 0, False))
        try:
            for step in range(settings.max_steps):
                if disturbance is not None:
                    disturbance.before_step(step, info)
                if self.aggregator.needs_query(step):
                    self.aggregator.add(self.predict(observation, inputs), step)
                observation, _, _, truncated, info = env.step(self.aggregator.action(step))
                record["steps"] = step + 1
                record["final_progress"] = int(info["progress"])
                record["max_progress"] = max(record["max_progress"], record["final_progress"])
                if writer is not None:
                    writer.write(self._frame(observation, goal, instruction, step + 1,
                                             info["success"]))
                if info["unstable"]:
                    record["reason"] = f"physics became unstable at step {step + 1}"
                    return
                if info["success"]:
                    record["success"], record["steps_to_success"] = True, step + 1
                    return
                if truncated:
                    break
            record["reason"] = (f"not solved in {record['steps']} steps (progress stage "
                                f"{record['final_progress']} of 4, best {record['max_progress']})")
        finally:
            if disturbance is not None:
                record["disturbance"] = disturbance.record()


def policy_runner(checkpoint: str | Path, *, agg_range: int = 100, agg_lambda: float = 0.01,
                  query_every: int | None = None, render_size: tuple[int, int] | None = None,
                  bf16: bool = False, device: str = "cpu") -> _Roller:
    """The evaluator's policy in the loop for other loops (``foam deploy``): the loaded policy,
    its instruction table and temporal aggregator, ``episode_inputs(instruction, goal)`` and
    ``predict(observation, inputs)``; the same frames and actions as an evaluation rollout."""
    from foam.policy.policy import check_checkpoint

    checkpoint = resolve_checkpoint(checkpoint)
    config = check_checkpoint(checkpoint)
    settings = _Settings(
        checkpoint=checkpoint, goal=NoGoal(), disturbance=None, agg_range=agg_range,
        agg_lambda=agg_lambda, query_every=config.query_every if query_every is None else query_every,
        max_steps=1, render_size=render_size or recorded_image_size(checkpoint), bf16=bf16,
        device=device, threads=1, video_dir=None, video_suffix="")
    return _Roller(settings)


_WORKER: _Roller | None = None


def _init_worker(settings: _Settings) -> None:
    # Mesa's software rasterizer (llvmpipe) starts one thread per core in every process; with
    # one worker per core those oversubscribe the machine and halve throughput (measured:
    # 2 workers at 96x128, 8.3 rollouts/min with them, 17.0 with one thread each). Set before
    # the worker's first GL context; an explicit LP_NUM_THREADS wins.
    os.environ.setdefault("LP_NUM_THREADS", str(settings.threads))
    import torch

    global _WORKER
    torch.set_num_threads(settings.threads)
    _WORKER = _Roller(settings)


def _run_in_worker(job: EpisodeJob) -> dict[str, Any]:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(job)


def _run_jobs(settings: _Settings, jobs: list[EpisodeJob], workers: int,
              progress: Callable[[dict[str, Any]], None] | None) -> list[dict[str, Any]]:
    records = []
    if workers <= 1:
        with _torch_threads(settings.threads):
            roller = _Roller(settings)
            try:
                for job in jobs:
                    records.append(roller.run(job))
                    if progress:
                        progress(records[-1])
            finally:
                roller.close()
        return records
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_init_worker,
                             initargs=(settings,)) as pool:
        futures = [pool.submit(_run_in_worker, job) for job in jobs]
        try:
            for future in as_completed(futures):
                records.append(future.result())
                if progress:
                    progress(records[-1])
        except BrokenProcessPool as error:
            raise RuntimeError("an evaluation worker died (its traceback is above); with "
                               "workers=1 the evaluation runs in this process") from error
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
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
        _load_instructions(checkpoint)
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
    settings = _Settings(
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

