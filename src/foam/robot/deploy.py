"""``foam deploy``: a trained policy in closed loop on a robot, at a fixed rate, recorded.

Each tick (period ``1 / hz``) the loop

1. stops if a signal (SIGINT, SIGTERM) arrived, or if the observation is older than
   ``safety.stale_after_s`` (a stalled camera or a dropped joint stream);
2. asks the policy for the tick's action: the evaluator's own policy-in-the-loop
   (``foam.evaluate.policy_runner``), queried every ``query_every`` ticks and blended by
   temporal aggregation, so SimRobot from a seed gets exactly ``foam eval``'s actions;
3. passes it through :class:`~foam.robot.safety.SafetyFilter` (NaN stops, limits and step
   clamps, the workspace box) and sends what comes out;
4. sleeps to the next tick's start; a tick whose work overran the period counts, and more
   than ``safety.max_overruns`` overruns in a row stop the episode. A late tick does not make
   the next ones come faster (no burst of catch-up commands).

However it ends (the step limit, a safety stop, a signal, an exception), the arm is told to
stop and the episode recorded so far is written (atomically) as an episode file with the
safety events, the stop reason and the timing in its metadata.
"""

from __future__ import annotations

import json
import logging
import re
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from foam.robot.base import Observation, Robot
from foam.robot.safety import SafetyConfig, SafetyFilter, SafetyStop

logger = logging.getLogger(__name__)

__all__ = ["DeployConfig", "DeployResult", "deploy", "load_goal_image", "run_loop"]

Policy = Callable[[Observation, int], np.ndarray]
MAX_SLEEP_S = 0.05  # sleep in slices so a signal is seen promptly at low rates
MAX_RECORDED_EVENTS = 100


@dataclass(frozen=True)
class DeployConfig:
    """Attributes:
        hz: control rate of the loop.
        max_steps: ticks of one episode.
        safety: the safety settings (``foam.robot.safety``).
        record: folder for the episode file (None: not recorded).
        home_first: move the robot home (its slow planned motion) before the episode starts.
    """

    hz: float = 30.0
    max_steps: int = 900
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    record: Path | None = None
    home_first: bool = False

    def __post_init__(self) -> None:
        if not self.hz > 0 or self.max_steps < 1:
            raise ValueError(f"need hz > 0 and max_steps >= 1, got hz={self.hz}, max_steps={self.max_steps}")


@dataclass
class DeployResult:
    """What one deployed episode did. Times are seconds: ``starts`` of the ticks that sent a
    command (``time.perf_counter``), ``work`` from each start to its command, ``cpu_s`` the
    process CPU time (user + sys, all threads) the loop used."""

    robot: str
    steps: int
    stop_reason: str
    ending: str  # "max_steps", "signal" or "safety"
    events: list[dict[str, Any]]
    hz: float
    starts: np.ndarray
    work: np.ndarray
    cpu_s: float = 0.0
    episode: Path | None = None

    def timing(self) -> dict[str, float]:
        """Ticks on time (work within the period); jitter, the p50/p99 of |interval between
        tick starts - period| in ms; the median work and CPU time per tick in ms."""
        period = 1.0 / self.hz
        ticks = len(self.work)
        jitter = np.abs(np.diff(self.starts) - period) if ticks > 1 else np.zeros(1)
        return {"ticks": ticks, "on_time": float(np.mean(self.work <= period)) if ticks else 0.0,
                "jitter_p50_ms": 1e3 * float(np.percentile(jitter, 50)),
                "jitter_p99_ms": 1e3 * float(np.percentile(jitter, 99)),
                "work_p50_ms": 1e3 * float(np.median(self.work)) if ticks else 0.0,
                "cpu_ms_per_tick": 1e3 * self.cpu_s / max(ticks, 1)}

    def to_dict(self) -> dict[str, Any]:
        return {"robot": self.robot, "steps": self.steps, "stop_reason": self.stop_reason, "ending": self.ending,
                "hz": self.hz,
                "events": self.events, "timing": self.timing(),
                "episode": None if self.episode is None else str(self.episode)}

    def summary(self) -> str:
        timing = self.timing()
        lines = [f"{self.robot}: {self.steps} steps at {self.hz:g} Hz, stopped: {self.stop_reason}",
                 f"ticks on time {timing['on_time']:.1%}, start jitter p50 {timing['jitter_p50_ms']:.2f} ms, "
                 f"p99 {timing['jitter_p99_ms']:.2f} ms",
                 f"{len(self.events)} safety events" + "".join(f"\n  step {e['step']}: {e['kind']}: {e['detail']}"
                                                          for e in self.events[:5])]
        if self.episode is not None:
            lines.append(f"wrote {self.episode}")
        return "\n".join(lines)


class _Signals:
    """SIGINT/SIGTERM set a flag the loop reads (handlers only in the main thread)."""

    def __init__(self) -> None:
        self.received: str | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _Signals:
        if threading.current_thread() is threading.main_thread():
            for number in (signal.SIGINT, signal.SIGTERM):
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def _handle(self, number: int, frame) -> None:
        self.received = signal.Signals(number).name

    def __exit__(self, *exc_info) -> None:
        for number, handler in self._previous.items():
            signal.signal(number, handler)


class _Recorder:
    """The episode so far: each sent command with the observation it answered."""

    def __init__(self) -> None:
        self.qpos: list[np.ndarray] = []
        self.qvel: list[np.ndarray] = []
        self.action: list[np.ndarray] = []
        self.images: dict[str, list[np.ndarray]] = {}

    def add(self, observation: Observation, action: np.ndarray, hz: float) -> None:
        qvel = observation.qvel
        if qvel is None:  # finite difference of the measured posture
            qvel = (observation.qpos - self.qpos[-1]) * hz if self.qpos else np.zeros_like(observation.qpos)
        self.qpos.append(np.asarray(observation.qpos, np.float32))
        self.qvel.append(np.asarray(qvel, np.float32))
        self.action.append(np.asarray(action, np.float32))
        for camera, frame in observation.images.items():
            self.images.setdefault(camera, []).append(frame)

    def write(self, folder: Path, robot: Robot, instruction: str, hz: float, extras: dict[str, Any]) -> Path:
        from foam.data.episode import Episode, write_episode

        info = robot.episode_info()
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
        name = re.sub(r"[^A-Za-z0-9_-]+", "-", robot.name)
        episode = Episode(
            task=info["task"], instruction=instruction, scenario=info["scenario"], category=info["category"],
            seed=int(info["seed"]), fps=int(info.get("fps", max(1, round(hz)))), qpos=np.stack(self.qpos), qvel=np.stack(self.qvel),
            action=np.stack(self.action), initial_state=np.asarray(info["initial_state"], np.float64),
            images={camera: np.stack(frames) for camera, frames in self.images.items()},
            sim=bool(info["sim"]), extras=extras | ({"success": info["success"]} if "success" in info else {}))
        return write_episode(Path(folder) / f"deploy_{stamp}_{name}.hdf5", episode)


def run_loop(robot: Robot, policy: Policy, config: DeployConfig, *, instruction: str,
             extras: dict[str, Any] | None = None) -> DeployResult:
    """One episode of ``policy`` on ``robot`` (see the module docstring); never raises before
    the arm was told to stop and the episode was written."""
    period = 1.0 / config.hz
    safety = SafetyFilter(robot.limits, config.hz, config.safety, robot.tool_positions)
    recorder = _Recorder()
    starts, work = [], []
    stop_reason, ending = f"max_steps ({config.max_steps})", "max_steps"
    error: BaseException | None = None
    cpu_started = time.process_time()
    with _Signals() as signals:
        try:
            observation = robot.observe()
            safety.reset(observation.qpos)
            overruns = 0
            next_start = time.perf_counter()
            for step in range(config.max_steps):
                while not signals.received and (remaining := next_start - time.perf_counter()) > 0:
                    time.sleep(min(remaining, MAX_SLEEP_S))
                started = time.perf_counter()
                if signals.received:
                    break
                if step:
                    observation = robot.observe()
                age = time.monotonic() - observation.stamp
                if age > config.safety.stale_after_s:
                    stop_reason = f"stale observation ({age:.3f} s old, limit {config.safety.stale_after_s} s)"
                    ending = "safety"
                    safety.event(step, "stale_observation", stop_reason)
                    break
                try:
                    action = safety(policy(observation, step), step)
                except SafetyStop as stop:
                    stop_reason, ending = f"safety: {stop}", "safety"
                    break
                robot.command(action)
                recorder.add(observation, action, config.hz)
                done = time.perf_counter()
                starts.append(started)
                work.append(done - started)
                overruns = overruns + 1 if done - started > period else 0
                if overruns > config.safety.max_overruns:
                    stop_reason = (f"{overruns} ticks in a row overran the {1e3 * period:.1f} ms budget "
                                   f"(limit {config.safety.max_overruns})")
                    ending = "safety"
                    safety.event(step, "overrun", stop_reason)
                    break
                # After an overrun the next tick starts at once: late ticks never bunch up.
                next_start = max(next_start + period, done)
            if signals.received:
                stop_reason, ending = f"signal {signals.received}", "signal"
                safety.event(len(recorder.action), "signal", f"{signals.received}: stopping the arm")
        except BaseException as caught:  # the arm stops and the episode is kept first
            error = caught
            stop_reason = f"error: {type(caught).__name__}: {caught}"
        finally:
            robot.stop()
            cpu_s = time.process_time() - cpu_started
        episode = None
        if config.record is not None and recorder.action:
            kinds = [event["kind"] for event in safety.events]
            # HDF5 attributes hold 64 KiB: the first events in full, every kind counted.
            metadata = {"deploy_robot": robot.name, "deploy_hz": float(config.hz), "deploy_stop_reason": stop_reason,
                        "safety_events": json.dumps(safety.events[:MAX_RECORDED_EVENTS]),
                        "safety_event_counts": json.dumps({kind: kinds.count(kind) for kind in sorted(set(kinds))}),
                        **(extras or {})}
            episode = recorder.write(config.record, robot, instruction, config.hz, metadata)
    if error is not None:
        raise error
    return DeployResult(robot=robot.name, steps=len(recorder.action), stop_reason=stop_reason, ending=ending,
                        events=safety.events, hz=config.hz, starts=np.array(starts), work=np.array(work), cpu_s=cpu_s,
                        episode=episode)


def load_goal_image(path: str | Path) -> np.ndarray:
    """An (H, W, 3) uint8 RGB goal image from a PNG/JPEG file (alpha dropped)."""
    import imageio.v3 as iio

    from foam.errors import InputFileError, reading

    path = Path(path)
    fix = "give --goal-image an RGB PNG or JPEG of the scene done (e.g. from foam render)"
    with reading(path, fix):
        image = iio.imread(path)
    if image.ndim != 3 or image.shape[2] not in (3, 4) or image.dtype != np.uint8:
        raise InputFileError(path, f"is a {image.shape} {image.dtype} image, not 8-bit RGB", fix)
    return np.ascontiguousarray(image[..., :3])


class _FirstView:
    """What a goal provider sees of a real deployment: the first observation and the
    instruction, in the shape of the env it gets in an evaluation."""

    def __init__(self, observation: Observation, instruction: str, name: str):
        from types import SimpleNamespace

        self.unwrapped = self
        self.observation = observation
        self.task = SimpleNamespace(name=name, instruction=instruction)

    def render(self) -> np.ndarray:
        return self.observation.images["head"]


def make_robot(spec: str, *, hz: float, cameras: Sequence[str] = (), sim_cameras: Sequence[str] = ("head",),
               image_size: tuple[int, int] = (480, 640), seed: int = 0, max_steps: int = 450) -> Robot:
    """A robot from ``sim:TASK``, ``ur:HOST`` or ``xarm:HOST``; ``cameras`` are the real arms'
    ``NAME=opencv:DEVICE`` / ``NAME=realsense[:SERIAL]`` sources (SimRobot renders its own)."""
    kind, sep, target = spec.partition(":")
    if not sep or not target or kind not in ("sim", "ur", "xarm"):
        raise ValueError(f"--robot {spec!r} is not sim:TASK, ur:HOST or xarm:HOST")
    if kind == "sim":
        from foam.robot.sim import SimRobot
        from foam.sim.registry import get_task

        return SimRobot(get_task(target).name, seed=seed, image_size=image_size, cameras=tuple(sim_cameras),
                        max_steps=max_steps)
    from foam.robot.cameras import make_camera

    sources = {}
    try:
        for camera_spec in cameras:
            camera = make_camera(camera_spec)
            sources[camera.name] = camera
        if kind == "ur":
            from foam.robot.ur import URRobot

            return URRobot(target, cameras=sources, hz=hz)
        from foam.robot.xarm import XArmRobot

        return XArmRobot(target, cameras=sources, hz=hz)
    except BaseException:
        for camera in sources.values():
            camera.close()
        raise


def deploy(checkpoint: str | Path, robot: str | Robot, *, instruction: str, config: DeployConfig,
           goal_image: str | Path | np.ndarray | None = None, goal: str | None = None,
           cameras: Sequence[str] = (), seed: int = 0, agg_range: int = 100, agg_lambda: float = 0.01,
           query_every: int | None = None, device: str = "cpu") -> DeployResult:
    """Run ``checkpoint`` on ``robot`` for one episode (see the module docstring).

    Args:
        checkpoint: a checkpoint or training folder, as ``foam eval`` takes.
        robot: a Robot, or ``sim:TASK`` / ``ur:HOST`` / ``xarm:HOST``.
        instruction: the language instruction.
        goal_image: the goal image (file or array) of a goal-conditioned policy.
        goal: ``generated:MODEL``: imagine the goal from the first frame instead.
        cameras: camera sources of a real arm (``make_camera`` specs).
        seed: SimRobot's reset seed (``foam eval``'s trial i runs seed 10_000_000 + i).
        agg_range, agg_lambda, query_every: temporal aggregation, as ``foam eval``.
    """
    from foam.evaluate import policy_runner, resolve_checkpoint

    checkpoint = resolve_checkpoint(checkpoint)
    runner = policy_runner(checkpoint, agg_range=agg_range, agg_lambda=agg_lambda, query_every=query_every,
                           device=device)
    features = runner.features
    if isinstance(robot, str):
        robot = make_robot(robot, hz=config.hz, cameras=cameras, sim_cameras=features.cameras,
                           image_size=runner.render_size, seed=seed, max_steps=config.max_steps)
    try:
        _check_robot(robot, features)
        if config.home_first:
            robot.home()
        goal_frame = _goal_frame(runner, robot, instruction, goal_image, goal, seed)
        inputs = runner.episode_inputs(instruction, goal_frame, robot.observe().images["head"])
        runner.aggregator.reset()
        aggregator = runner.aggregator

        def act(observation: Observation, step: int) -> np.ndarray:
            if aggregator.needs_query(step):
                view = {"images": observation.images, "qpos": np.asarray(observation.qpos, np.float32)}
                aggregator.add(runner.predict(view, inputs), step)
            return aggregator.action(step)

        goal_name = goal or ("an image array" if isinstance(goal_image, np.ndarray) else str(goal_image or "none"))
        extras = {"deploy_checkpoint": str(checkpoint), "deploy_goal": goal_name}
        return run_loop(robot, act, config, instruction=instruction, extras=extras)
    finally:
        robot.stop()  # again after the loop's own stop: also ends a move home cut short by Ctrl-C
        robot.close()


def _check_robot(robot: Robot, features) -> None:
    missing = [camera for camera in features.cameras if camera not in robot.cameras]
    if missing:
        raise ValueError(f"the policy reads cameras {list(features.cameras)} but {robot.name} has "
                         f"{list(robot.cameras)}; add --camera NAME=SOURCE for {missing}")
    if "head" not in robot.cameras:
        raise ValueError(f"{robot.name} has no 'head' camera (episodes keep their goal from it); "
                         "name one camera head")
    if (features.state_dim, features.action_dim) != (robot.limits.dim, robot.limits.dim):
        raise ValueError(f"the policy takes state {features.state_dim} and acts in {features.action_dim} "
                         f"dimensions, {robot.name} has {robot.limits.dim} ({', '.join(robot.limits.names)}); "
                         "deploy a policy trained on this robot's data")


def _goal_frame(runner, robot: Robot, instruction: str, goal_image, goal: str | None, seed: int):
    if not runner.uses_goal:
        return None
    if goal is not None:
        from foam.goal.providers import make_goal_provider

        name, sep, model = goal.partition(":")
        if name != "generated" or not sep or not model:
            raise ValueError(f"--goal {goal!r} is not generated:MODEL")
        provider = make_goal_provider("generated", model)
        try:
            # SimRobot hands over its env, exactly what the provider gets in an evaluation.
            scene = getattr(robot, "env", None) or _FirstView(robot.observe(), instruction, robot.name)
            return provider.goal_for(scene, seed)
        finally:
            provider.close()
    if goal_image is None:
        raise ValueError("this policy is goal-conditioned: give --goal-image F.png or --goal generated:MODEL")
    return goal_image if isinstance(goal_image, np.ndarray) else load_goal_image(goal_image)
