"""Success-filtered, parallel, resumable recording of scripted-expert demonstrations.

Episode ``i`` of a task tries seeds ``seed + i + attempt * SEED_STRIDE`` for ``attempt = 0,
1, ...`` until the expert succeeds, so which seed each file holds depends only on the command,
never on the number of workers or on what was already on disk. Each file is written to a
temporary name and renamed when complete (``write_episode``), so a killed recording leaves no
file that looks whole, and re-running the command skips the files already there.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from foam.files import TEMP_SUFFIX
from foam.workers import spawn_pool

SEED_STRIDE = 100_003
MAX_EPISODES_PER_TASK = SEED_STRIDE - 1


class RecordError(RuntimeError):
    """A task whose expert kept failing: names the task and its success rate."""


@dataclass(frozen=True)
class ExecutionNoise:
    """Recovery (DART-style) data: the env executes the expert's arm targets plus smooth noise,
    and the episode records the expert's own targets as the labels.

    The expert follows its plan from the initial state, so from a state the noise pushed the
    arm into, its next target leads back to the plan: the demonstrations then show
    corrections that a policy needs once its own errors take it off the demonstrated states.
    The noise is an AR(1) process per arm joint with stationary std ``std`` (rad) and
    correlation time ``steps``, drawn from the episode's seed, so a recording is reproducible.
    Grippers are never perturbed.
    """

    std: float = 0.0
    steps: float = 10.0

    def __post_init__(self):
        if self.std < 0 or self.steps < 1:
            raise ValueError(f"execution noise needs std >= 0 and steps >= 1, got {self.std} and {self.steps}")

    def perturber(self, seed: int):
        """``action -> executed action`` for one episode, or None when the noise is off."""
        if self.std == 0:
            return None
        from foam.sim.rollout import ARM_JOINTS

        rng = np.random.default_rng([seed, 0xDA27])
        keep = float(np.exp(-1.0 / self.steps))
        fresh = self.std * float(np.sqrt(1.0 - keep**2))
        state = rng.normal(0.0, self.std, len(ARM_JOINTS))

        def perturb(action: np.ndarray) -> np.ndarray:
            nonlocal state
            executed = action.copy()
            executed[ARM_JOINTS] += state.astype(action.dtype)
            state = keep * state + fresh * rng.normal(0.0, 1.0, len(ARM_JOINTS))
            return executed

        return perturb

    def extras(self) -> dict:
        return {"execution_noise_std": self.std, "execution_noise_steps": self.steps} if self.std else {}


@dataclass(frozen=True)
class RecordJob:
    task: str
    index: int
    seed: int
    path: Path
    image_size: tuple[int, int]
    cameras: tuple[str, ...]
    max_attempts: int
    max_steps: int
    options: tuple = ()
    codec: str = "zstd"
    execution_noise: ExecutionNoise = ExecutionNoise()


@dataclass
class RecordOutcome:
    task: str
    index: int
    path: Path | None
    seed: int | None
    attempts: int
    failed_seeds: list[int] = field(default_factory=list)
    skipped: bool = False


@dataclass
class RecordSummary:
    out: Path
    written: int
    skipped: int
    attempts: dict[str, int]
    successes: dict[str, int]
    seconds: float

    def to_dict(self) -> dict:
        return {"out": str(self.out), "written": self.written, "skipped": self.skipped,
                "attempts": self.attempts, "successes": self.successes, "seconds": self.seconds}


def episode_path(out: Path, task: str, index: int) -> Path:
    return out / f"{task}_ep{index:05d}.hdf5"


def record_seed(base_seed: int, index: int, attempt: int) -> int:
    return base_seed + index + attempt * SEED_STRIDE


_ENVS: dict = {}


def _env_for(job: RecordJob):
    """One env per task and process, reused across that process's episodes."""
    from foam import make

    key = (job.task, job.image_size, job.cameras, job.max_steps, job.options)
    if key not in _ENVS:
        _ENVS[key] = make(job.task, image_size=job.image_size, cameras=job.cameras, max_steps=job.max_steps,
                          options=dict(job.options))
    return _ENVS[key]


def _rollout(env, seed: int, execution_noise: ExecutionNoise):
    """One expert episode with observations paired with the actions taken from them (ACT's
    convention); the goal image is the last recorded head frame."""
    from foam.sim.rollout import run_expert_episode

    qpos, qvel, actions, frames = [], [], [], {camera: [] for camera in env.unwrapped.cameras}

    def keep(observation, action, next_observation, info):
        qpos.append(observation["qpos"])
        qvel.append(observation["qvel"])
        actions.append(action)
        for camera, image in observation.get("images", {}).items():
            frames[camera].append(image)

    result = run_expert_episode(env, seed, on_step=keep, perturb=execution_noise.perturber(seed))
    return result, env.unwrapped.initial_state, qpos, qvel, actions, frames


def record_one(job: RecordJob) -> RecordOutcome:
    from foam.data.episode import Episode, write_episode

    env = _env_for(job)
    task = env.unwrapped.task
    failed = []
    for attempt in range(job.max_attempts):
        seed = record_seed(job.seed, job.index, attempt)
        result, initial_state, qpos, qvel, actions, frames = _rollout(env, seed, job.execution_noise)
        if not result.success:
            failed.append(seed)
            continue
        images = {camera: np.stack(stack) for camera, stack in frames.items()}
        episode = Episode(task=task.name, instruction=task.instruction, scenario=task.scenario,
                          category=task.category, seed=seed, fps=50, qpos=np.stack(qpos), qvel=np.stack(qvel),
                          action=np.stack(actions), initial_state=initial_state, images=images,
                          extras={"attempt": attempt, "steps_to_success": int(result.steps_to_success),
                                  **job.execution_noise.extras(),
                                  **({"scenario_options": json.dumps(dict(job.options))} if job.options else {})})
        job.path.parent.mkdir(parents=True, exist_ok=True)
        write_episode(job.path, episode, codec=job.codec, overwrite=True)
        return RecordOutcome(task.name, job.index, job.path, seed, attempt + 1, failed)
    return RecordOutcome(task.name, job.index, None, None, job.max_attempts, failed)


def _hashable(value):
    """JSON lists as tuples: options key the per-process env cache, and dataclasses hold tuples."""
    return tuple(_hashable(v) for v in value) if isinstance(value, list) else value


def _is_complete(path: Path) -> bool:
    from foam.data.episode import validate_episode

    return path.exists() and not validate_episode(path)


def record(tasks: list[str], episodes: int, out: str | Path, seed: int = 0, image_size: tuple[int, int] = (480, 640),
           cameras: tuple[str, ...] = ("head",), workers: int = 1, max_attempts: int = 10, max_steps: int = 450,
           options: dict | None = None, codec: str = "zstd", progress: bool = True,
           execution_noise: ExecutionNoise = ExecutionNoise()) -> RecordSummary:
    """Record ``episodes`` successful expert episodes of each task into ``out/`` (one file each).

    ``options`` are scenario option overrides applied to every task (see ``foam.make``).
    ``codec`` "zstd" (default: fast, needs ``import hdf5plugin`` to read with plain h5py) or
    "gzip" (readable by any HDF5 build, ~3x slower to write).
    ``execution_noise`` makes recovery data (see ``ExecutionNoise``); episodes that fail under
    it are retried on the next seed like any other failure.

    Raises RecordError naming the task and the expert's success rate when an episode needs
    more than ``max_attempts`` tries.
    """
    import time

    from tqdm import tqdm

    if not 0 < episodes <= MAX_EPISODES_PER_TASK:
        raise ValueError(f"--episodes must be between 1 and {MAX_EPISODES_PER_TASK}, got {episodes}")
    if max_attempts < 1:
        raise ValueError(f"max_attempts must be at least 1, got {max_attempts}")
    from foam.sim.env import scenario_options
    from foam.sim.registry import get_scenario, get_task

    options = {key: _hashable(value) for key, value in (options or {}).items()}
    for scenario in {get_task(task).scenario for task in tasks}:
        scenario_options(get_scenario(scenario), options)  # an unknown option fails before anything is written
    started = time.time()
    out = Path(out)
    jobs, skipped = [], 0
    for task in tasks:
        for index in range(episodes):
            path = episode_path(out, task, index)
            if _is_complete(path):
                skipped += 1
                continue
            for stale in path.parent.glob(f".{path.name}.*{TEMP_SUFFIX}"):
                stale.unlink()  # left by a recorder that was killed mid-write
            jobs.append(RecordJob(task, index, seed, path, tuple(image_size), tuple(cameras), max_attempts, max_steps,
                                  tuple(sorted(options.items())), codec, execution_noise))
    attempts = {task: 0 for task in tasks}
    successes = {task: 0 for task in tasks}
    written = 0
    bar = tqdm(total=len(jobs), desc="record", unit="ep", disable=not progress or None)

    def account(outcome: RecordOutcome) -> None:
        nonlocal written
        attempts[outcome.task] += outcome.attempts
        if outcome.path is not None:
            successes[outcome.task] += 1
            written += 1
        bar.update(1)
        if outcome.path is None:
            rate = successes[outcome.task] / max(attempts[outcome.task], 1)
            raise RecordError(
                f"task {outcome.task}: the expert failed {outcome.attempts} attempts in a row for episode "
                f"{outcome.index} (seeds {outcome.failed_seeds[:3]}...); its success rate so far is "
                f"{successes[outcome.task]}/{attempts[outcome.task]} = {rate:.0%}. "
                f"Check the task with `foam expert {outcome.task}` or raise --max-attempts")

    try:
        if workers <= 1:
            for job in jobs:
                account(record_one(job))
        else:
            with spawn_pool(min(workers, os.cpu_count() or 1)) as pool:
                pending = {pool.submit(record_one, job) for job in jobs}
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for future in done:
                        account(future.result())
    finally:
        bar.close()
    return RecordSummary(out, written, skipped, attempts, successes, time.time() - started)
