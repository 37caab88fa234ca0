"""Goal providers: where the goal image of an evaluation episode comes from.

Every provider answers ``goal_for(env, seed)`` right after ``env.reset``: the goal image for
that episode as an (H, W, 3) uint8 head-camera frame, or None for a policy without one. The
image may have any size; the evaluator resizes it to the policy's input exactly as training
resized its goal frames.

- ``oracle``: the scripted expert runs from the episode's initial state in a separate env of
  the same scene and image size, and its last frame is the goal — how the authors evaluated,
  and the same frame the recorder stores as an episode's goal (the head frame observed before
  the last of the episode's 450 actions).
- ``none``: no goal image (language-only policies).
- ``recorded``: the goal image of a recorded episode of the same task (another initial
  layout, so it shows the task done, not this scene's exact outcome).
- ``generated``: goal imagination (``foam imagine``): a model imagines the goal from the
  episode's first frame and instruction; it plugs in through
  ``foam.goal.imagine.load_provider(model)`` (:class:`GoalUnavailableError` where that module
  is missing).

Providers are picklable (caches and envs are dropped), so each evaluation worker gets its own.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
from collections import OrderedDict
from collections.abc import Iterable
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

__all__ = [
    "EPISODE_STEPS",
    "GOAL_PROVIDERS",
    "GeneratedGoal",
    "GoalProvider",
    "GoalUnavailableError",
    "NoGoal",
    "OracleGoal",
    "RecordedGoal",
    "make_goal_provider",
]

# The recorder's episode length (benchmark spec: 450 steps for every task): the oracle's goal
# is the frame the recorder would store, whatever the evaluation's own step limit.
EPISODE_STEPS = 450


class GoalUnavailableError(ValueError):
    """The requested goal source is not available in this installation."""


class GoalProvider:
    """The protocol: ``goal_for`` after each reset; ``check`` once before an evaluation."""

    name: ClassVar[str] = ""

    def goal_for(self, env, seed: int) -> np.ndarray | None:
        """The goal image of the episode ``env`` was just reset to with ``seed``."""
        raise NotImplementedError

    def check(self, tasks: Iterable[str]) -> None:
        """Raise ValueError naming a task this provider cannot serve (before any rollout)."""

    def episode_info(self, env, seed: int) -> dict[str, Any]:
        """Extra JSON-ready facts about the last goal for ``(env, seed)``, kept per episode."""
        return {}

    def to_dict(self) -> dict[str, Any]:
        """``{"name": ..., **settings}`` for the results' config."""
        return {"name": self.name}

    def close(self) -> None:
        """Release envs and renderers the provider holds."""


class NoGoal(GoalProvider):
    """No goal image: for policies conditioned on the instruction only."""

    name = "none"

    def goal_for(self, env, seed: int) -> None:
        return None


class _LRU(OrderedDict):
    """A small least-recently-used cache (goal frames are up to 0.9 MB each)."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def get_item(self, key):
        if key in self:
            self.move_to_end(key)
            return self[key]
        return None

    def put(self, key, value) -> None:
        self[key] = value
        self.move_to_end(key)
        while len(self) > self.size:
            self.popitem(last=False)


class OracleGoal(GoalProvider):
    """The final frame of the scripted expert run from the episode's own initial state.

    The expert runs in a second env of the same task, scene, scenario options and image size
    (one per configuration, reused), restored to ``env.initial_state``; nothing renders
    until the goal frame. Frames are cached per (task, initial state, image size, scene,
    options), i.e. per (task, seed) within one evaluation, ``cache_size`` at most.

    Args:
        steps: the length of the expert episode whose last observed frame is the goal
            (the recorder's 450 by default, independent of the evaluation's ``max_steps``).
        cache_size: goal frames kept.
    """

    name = "oracle"

    def __init__(self, steps: int = EPISODE_STEPS, cache_size: int = 64):
        if steps < 1 or cache_size < 1:
            raise ValueError(f"steps={steps}, cache_size={cache_size} are invalid: need both >= 1")
        self.steps = int(steps)
        self.cache_size = int(cache_size)
        self._envs: dict[tuple, Any] = {}
        self._cache = _LRU(self.cache_size)

    def __getstate__(self) -> dict[str, Any]:
        return {"steps": self.steps, "cache_size": self.cache_size}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "steps": self.steps}

    def goal_for(self, env, seed: int) -> np.ndarray:
        frame, _ = self._goal(env.unwrapped, seed)
        return frame.copy()

    def episode_info(self, env, seed: int) -> dict[str, Any]:
        return {"goal_expert_success": self._goal(env.unwrapped, seed)[1]}

    def _key(self, env) -> tuple:
        state = hashlib.sha256(env.initial_state.tobytes()).hexdigest()
        return env.task.name, state, env.image_size, env.scene, env.options

    def _goal(self, env, seed: int) -> tuple[np.ndarray, bool]:
        if env.initial_state is None:
            raise RuntimeError("goal_for needs an env that has been reset")
        key = self._key(env)
        cached = self._cache.get_item(key)
        if cached is None:
            cached = self._run_expert(env, seed)
            self._cache.put(key, cached)
        return cached

    def _expert_env(self, env):
        from foam.sim.env import FoamEnv

        key = (env.task.name, env.image_size, env.scene, env.options)
        if key not in self._envs:
            # Field by field (not dataclasses.asdict, which would also turn nested option
            # dataclasses into dicts).
            options = {f.name: getattr(env.options, f.name)
                       for f in dataclasses.fields(env.options)}
            self._envs[key] = FoamEnv(env.task.name, image_size=env.image_size, cameras=(),
                                      max_steps=self.steps, scene=env.scene, options=options)
        return self._envs[key]

    def _run_expert(self, env, seed: int) -> tuple[np.ndarray, bool]:
        from foam import expert

        oracle = self._expert_env(env)
        observation, _ = oracle.reset(options={"initial_state": env.initial_state, "seed": seed})
        policy = expert(oracle)
        success = False
        # The recorder keeps the observation before each action; its last is taken after
        # steps - 1 actions, and that frame is the episode's goal image.
        for _ in range(self.steps - 1):
            observation, _, _, _, info = oracle.step(policy.act(observation))
            success = success or info["success"]
            if info["unstable"]:
                break
        return oracle.render(), bool(success)

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


class RecordedGoal(GoalProvider):
    """The goal image stored in a recorded episode of the episode's task.

    ``source`` is an episode file or a folder of them. Episodes are indexed by task; for an
    evaluation seed the provider takes that task's episode ``seed % count`` (in file name
    order), so each trial sees a fixed, reproducible goal.
    """

    name = "recorded"

    def __init__(self, source: str | Path, cache_size: int = 64):
        from foam.data.episode import EPISODE_SUFFIX, episode_files, read_info
        from foam.errors import InputFileError

        self.source = Path(source)
        if self.source.is_dir():
            files = episode_files(self.source)
        elif self.source.is_file():
            if self.source.suffix != EPISODE_SUFFIX:
                raise InputFileError(self.source, f"is not an episode file ({EPISODE_SUFFIX})",
                                     "give --goal-source a recorded episode or a folder of them")
            files = [self.source]
        else:
            raise FileNotFoundError(f"recorded goals: {self.source} is neither an episode file "
                                    "nor a folder")
        if not files:
            raise FileNotFoundError(f"recorded goals: no episode files in {self.source}")
        self.cache_size = int(cache_size)
        self._files: dict[str, list[Path]] = {}
        for path in sorted(files):
            self._files.setdefault(read_info(path).task, []).append(path)
        self._cache = _LRU(self.cache_size)

    def __getstate__(self) -> dict[str, Any]:
        return {"source": self.source, "cache_size": self.cache_size, "files": self._files}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.source, self.cache_size = state["source"], state["cache_size"]
        self._files = state["files"]
        self._cache = _LRU(self.cache_size)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "source": str(self.source)}

    def check(self, tasks: Iterable[str]) -> None:
        """Also reads every goal image the tasks may use: a damaged episode fails here,
        before any rollout, rather than one rollout in ``count``."""
        tasks = sorted(set(tasks))
        self._check_recorded(tasks)
        for task in tasks:
            for path in self._files[task]:
                self._goal(path)

    def _check_recorded(self, tasks: Iterable[str]) -> None:
        missing = sorted(set(tasks) - set(self._files))
        if missing:
            raise ValueError(f"recorded goals: {self.source} has no episode of "
                             f"{', '.join(missing)}")

    def path_for(self, task: str, seed: int) -> Path:
        self._check_recorded([task])
        files = self._files[task]
        return files[seed % len(files)]

    def goal_for(self, env, seed: int) -> np.ndarray:
        return self._goal(self.path_for(env.unwrapped.task.name, seed)).copy()

    def _goal(self, path: Path) -> np.ndarray:
        from foam.data.episode import read_episode

        goal = self._cache.get_item(path)
        if goal is None:
            goal = read_episode(path, load_images=False).goal_image
            self._cache.put(path, goal)
        return goal

    def episode_info(self, env, seed: int) -> dict[str, Any]:
        return {"goal_episode": self.path_for(env.unwrapped.task.name, seed).name}


class GeneratedGoal(GoalProvider):
    """Goal imagination: a generative model draws the goal from the first frame and the
    instruction.

    The model lives in ``foam.goal.imagine`` (``foam imagine``), which plugs in here by
    defining ``load_provider(model: str | Path | None) -> GoalProvider``; this class loads it
    lazily and delegates to it. Until that module exists, constructing it raises
    :class:`GoalUnavailableError`.
    """

    name = "generated"

    def __init__(self, model: str | Path | None = None):
        self.model = model
        try:
            imagine = importlib.import_module("foam.goal.imagine")
        except ModuleNotFoundError as error:
            if error.name != "foam.goal.imagine":
                raise  # the module exists but one of its own dependencies is missing
            raise GoalUnavailableError(
                "goal imagination is not available yet (see foam imagine)") from None
        self._provider: GoalProvider = imagine.load_provider(model)

    def __getstate__(self) -> dict[str, Any]:
        return {"model": self.model}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state)

    def to_dict(self) -> dict[str, Any]:
        """The imagination provider's own record (it names the resolved checkpoint)."""
        return {"model": None if self.model is None else str(self.model),
                **self._provider.to_dict(), "name": self.name}

    def check(self, tasks: Iterable[str]) -> None:
        self._provider.check(tasks)

    def goal_for(self, env, seed: int) -> np.ndarray:
        return self._provider.goal_for(env, seed)

    def episode_info(self, env, seed: int) -> dict[str, Any]:
        return self._provider.episode_info(env, seed)


GOAL_PROVIDERS: dict[str, type[GoalProvider]] = {
    "oracle": OracleGoal,
    "none": NoGoal,
    "recorded": RecordedGoal,
    "generated": GeneratedGoal,
}


def make_goal_provider(name: str | GoalProvider, source: str | Path | None = None) -> GoalProvider:
    """A provider by name; ``source`` is the episodes of ``recorded`` or the model of
    ``generated``. A GoalProvider instance is returned as is."""
    if isinstance(name, GoalProvider):
        return name
    if name not in GOAL_PROVIDERS:
        raise ValueError(f"unknown goal provider {name!r}; known: {', '.join(GOAL_PROVIDERS)}")
    if name == "recorded":
        if source is None:
            raise ValueError("the recorded goal provider needs a source: an episode file or folder")
        return RecordedGoal(source)
    if name == "generated":
        return GeneratedGoal(source)
    if source is not None:
        raise ValueError(f"the {name!r} goal provider takes no source (got {source})")
    return GOAL_PROVIDERS[name]()
