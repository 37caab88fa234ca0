"""Scenario and TaskSpec: a scenario is declarative pieces; the registry expands its grid."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import mujoco

    from foam.sim.expert import Plan
    from foam.sim.handles import Sim
    from foam.sim.scene import SceneConfig

CATEGORIES: tuple[str, ...] = ("dual_arm", "block", "cabinet", "locker", "others", "unseen")


@dataclass(frozen=True)
class TaskSpec:
    """One task: a point of a scenario's grid, with its unique instruction."""

    name: str
    scenario: str
    category: str
    arms: str
    instruction: str
    params: tuple[tuple[str, str], ...] = ()

    def __getitem__(self, key: str) -> str:
        return dict(self.params)[key]

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "scenario": self.scenario, "category": self.category, "arms": self.arms,
                "instruction": self.instruction, "params": dict(self.params)}


@dataclass(frozen=True, eq=False)
class Scenario:
    """The pieces of one scenario.

    Attributes:
        name: snake_case scenario name.
        category: one of ``CATEGORIES``.
        grid: axis name -> values; tasks are the product of the axes in this order.
        task_name: format string over the grid axes giving the unique task name.
        instruction: format string over the grid axes giving the instruction.
        arms: format string giving the acting arm(s): "left", "right", "both" or e.g. "{side}".
        options: the scenario's default options (a frozen dataclass: sizes, ranges, colours).
        scene: the default shared scene (table or not, ...).
        build: (spec, options, scene) -> None, adds the props.
        sample: (sim, task, options, scene, rng) -> None, writes the randomized initial state.
        success: (sim, task, options, scene) -> bool, the physical predicate (no hold time).
        progress: (sim, task, options, scene) -> int in 0..4, shaped diagnostic stages; 4 exactly
            when ``success`` holds (the env counts the hold time from it).
        plan: (sim, task, options, scene) -> Plan, the scripted expert's waypoints.
        derived: extra task parameters computed from each grid point (name -> function of the
            point's dict), usable in ``task_name``, ``instruction`` and ``arms`` like an axis
            (e.g. the receiving arm of a handover, the other side of the grid's ``side``).
    """

    name: str
    category: str
    grid: Mapping[str, tuple[str, ...]]
    task_name: str
    instruction: str
    arms: str
    options: Any
    build: Callable[[mujoco.MjSpec, Any, SceneConfig], None]
    sample: Callable[[Sim, TaskSpec, Any, SceneConfig, np.random.Generator], None]
    success: Callable[[Sim, TaskSpec, Any, SceneConfig], bool]
    progress: Callable[[Sim, TaskSpec, Any, SceneConfig], int]
    plan: Callable[[Sim, TaskSpec, Any, SceneConfig], Plan]
    scene: SceneConfig = field(default=None)  # type: ignore[assignment]
    derived: Mapping[str, Callable[[dict[str, str]], str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.category not in CATEGORIES:
            raise ValueError(f"scenario {self.name!r}: category {self.category!r} is not one of {CATEGORIES}")
        if self.scene is None:
            from foam.sim.scene import SceneConfig

            object.__setattr__(self, "scene", SceneConfig())

    def tasks(self) -> list[TaskSpec]:
        axes = list(self.grid)
        out = []
        for values in itertools.product(*(self.grid[axis] for axis in axes)):
            params = dict(zip(axes, values))
            params |= {name: derive(dict(params)) for name, derive in self.derived.items()}
            words = {key: value.replace("_", " ") for key, value in params.items()}
            out.append(TaskSpec(
                name=self.task_name.format(**params),
                scenario=self.name,
                category=self.category,
                arms=self.arms.format(**params),
                instruction=self.instruction.format(**words),
                params=tuple(params.items()),
            ))
        return out
