"""The ``generated`` goal provider and the imagined-goal cache that VLM-FoAM trains on."""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from foam.files import process_temp_path
from foam.goal.providers import GoalProvider, _LRU

GOAL_CAMERA = "head"
IMAGINED_DIRNAME = "imagined"


class ImaginedGoal(GoalProvider):
    """One goal per episode, imagined from its first head frame and its instruction.

    The noise seed is :func:`~foam.goal.imagine.metrics.generation_seed` of (instruction, episode
    seed), so reruns (and every worker) imagine the same goal. Goals are cached per (task,
    initial state); the model loads lazily in each worker process.
    """

    name = "generated"

    def __init__(self, model: str | Path, steps: int | None = None, cache_size: int = 64):
        from foam.goal.imagine.model import resolve_checkpoint

        self.model = resolve_checkpoint(model)
        self.steps = steps
        self.cache_size = int(cache_size)
        self._imaginer = None
        self._cache = _LRU(self.cache_size)

    def __getstate__(self) -> dict[str, Any]:
        return {"model": self.model, "steps": self.steps, "cache_size": self.cache_size}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "model": str(self.model), "steps": self.steps}

    def imaginer(self):
        if self._imaginer is None:
            from foam.goal.imagine.model import load_imaginer

            self._imaginer = load_imaginer(self.model)
        return self._imaginer

    def goal_for(self, env, seed: int) -> np.ndarray:
        from foam.goal.imagine.metrics import generation_seed

        base = env.unwrapped
        # A benchmark env renders its head camera; a real robot's first view (foam deploy)
        # only has the frame it observed.
        first = base.render_camera(GOAL_CAMERA) if hasattr(base, "render_camera") else base.render()
        state = getattr(base, "initial_state", None)
        key = (base.task.name, hashlib.sha256((first if state is None else state).tobytes()).hexdigest())
        goal = self._cache.get_item(key)
        if goal is None:
            instruction = base.task.instruction
            goal = self.imaginer().generate(first[None], [instruction], [generation_seed(instruction, seed)],
                                            self.steps)[0]
            self._cache.put(key, goal)
        return goal.copy()

    def episode_info(self, env, seed: int) -> dict[str, Any]:
        from foam.goal.imagine.metrics import generation_seed

        return {"goal_seed": generation_seed(env.unwrapped.task.instruction, seed)}

    def check(self, tasks: Iterable[str]) -> None:
        self.imaginer()  # weights that do not load fail before the first rollout


def load_provider(model: str | Path | None) -> ImaginedGoal:
    """The hook :class:`foam.goal.providers.GeneratedGoal` calls."""
    if model is None:
        raise ValueError("--goal generated needs --goal-source: an imagination checkpoint (foam imagine train)")
    return ImaginedGoal(model)


class ImaginedGoals:
    """Imagined goal images for training episodes, generated once and cached beside the data.

    ``DATA/.foam_cache/imagined/<checkpoint hash>/<episode>.npy`` holds each episode's goal at
    the model's size; the dataset crops and resizes it exactly as it does a recorded goal.
    ``key`` names the checkpoint in the frame cache's key, so recorded and imagined goals never
    share a cache file.
    """

    def __init__(self, model: str | Path, steps: int | None = None):
        from foam.goal.imagine.model import resolve_checkpoint

        self.model = resolve_checkpoint(model)
        self.steps = steps
        digest = hashlib.sha256()
        for path in sorted(self.model.rglob("*.safetensors")):
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
        digest.update(str(steps).encode())
        self.key = digest.hexdigest()[:16]

    def folder(self, data_dir: Path) -> Path:
        from foam.data.episode import CACHE_DIRNAME

        return data_dir / CACHE_DIRNAME / IMAGINED_DIRNAME / self.key

    def prepare(self, files: Sequence[str | Path]) -> None:
        """Imagine every episode's goal that is not cached yet (progress bar)."""
        from tqdm import tqdm

        from foam.data.episode import read_info
        from foam.goal.imagine.metrics import generation_seed
        from foam.goal.imagine.pairs import first_frame

        missing = [Path(f) for f in files if not self._path(Path(f)).exists()]
        if not missing:
            return
        from foam.goal.imagine.model import load_imaginer

        model = load_imaginer(self.model)
        for path in tqdm(missing, desc="imagining training goals", disable=None):
            info = read_info(path)
            goal = model.generate(first_frame(path)[None], [info.instruction],
                                  [generation_seed(info.instruction, info.seed)], self.steps)[0]
            target = self._path(path)
            target.parent.mkdir(parents=True, exist_ok=True)
            temp = process_temp_path(target)
            with open(temp, "wb") as file:
                np.save(file, goal)
            os.replace(temp, target)

    def _path(self, episode: Path) -> Path:
        return self.folder(episode.parent) / f"{episode.stem}.npy"

    def __call__(self, episode: str | Path) -> np.ndarray:
        """The imagined goal of one episode (after :meth:`prepare`)."""
        return np.load(self._path(Path(episode)))
