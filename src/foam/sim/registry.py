"""The task registry: the scenario modules from a literal list, expanded into TaskSpecs."""

from __future__ import annotations

import difflib
import importlib
from functools import lru_cache

from foam.sim.scenario import CATEGORIES, Scenario, TaskSpec

# One module per scenario; each exports SCENARIOS (Pick Color Blocks also holds the unseen one).
SCENARIO_MODULES: tuple[str, ...] = (
    "foam.sim.scenarios.pick_blocks",
    "foam.sim.scenarios.transfer_blocks",
    "foam.sim.scenarios.cover_markers",
    "foam.sim.scenarios.open_drawer",
    "foam.sim.scenarios.close_drawer",
)


@lru_cache(maxsize=1)
def _scenarios() -> dict[str, Scenario]:
    out: dict[str, Scenario] = {}
    for module_name in SCENARIO_MODULES:
        for scenario in importlib.import_module(module_name).SCENARIOS:
            if scenario.name in out:
                raise RuntimeError(f"scenario {scenario.name!r} is defined twice (in {module_name})")
            out[scenario.name] = scenario
    return out


@lru_cache(maxsize=1)
def _tasks() -> dict[str, TaskSpec]:
    out: dict[str, TaskSpec] = {}
    instructions: dict[str, str] = {}
    for scenario in _scenarios().values():
        for task in scenario.tasks():
            if task.name in out:
                raise RuntimeError(f"task {task.name!r} is defined twice")
            if task.instruction in instructions:
                raise RuntimeError(f"tasks {task.name!r} and {instructions[task.instruction]!r} share the "
                                   f"instruction {task.instruction!r}")
            out[task.name] = task
            instructions[task.instruction] = task.name
    return out


def _unknown(kind: str, name: str, known: list[str]) -> ValueError:
    close = difflib.get_close_matches(name, known, n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else "; see `foam tasks` for the list"
    return ValueError(f"unknown {kind} {name!r}{hint}")


def tasks() -> list[TaskSpec]:
    return list(_tasks().values())


def scenarios() -> list[Scenario]:
    return list(_scenarios().values())


def get_task(name: str) -> TaskSpec:
    try:
        return _tasks()[name]
    except KeyError:
        raise _unknown("task", name, list(_tasks())) from None


def get_scenario(name: str) -> Scenario:
    try:
        return _scenarios()[name]
    except KeyError:
        raise _unknown("scenario", name, list(_scenarios())) from None


def select_tasks(selectors: list[str] | tuple[str, ...]) -> list[TaskSpec]:
    """Tasks named by task names, scenario names, categories or ``all``, in registry order."""
    chosen: set[str] = set()
    all_tasks = tasks()
    for selector in selectors:
        if selector == "all":
            matched = [t for t in all_tasks if t.category != "unseen"]
        elif selector in CATEGORIES:
            matched = [t for t in all_tasks if t.category == selector]
        elif selector in _scenarios():
            matched = [t for t in all_tasks if t.scenario == selector]
        elif selector in _tasks():
            matched = [_tasks()[selector]]
        else:
            raise _unknown("task, scenario or category", selector,
                           list(_tasks()) + list(_scenarios()) + list(CATEGORIES) + ["all"])
        chosen.update(t.name for t in matched)
    return [t for t in all_tasks if t.name in chosen]


def register_gymnasium() -> None:
    """Register every task as ``foam/<task>`` (idempotent)."""
    import gymnasium

    for task in tasks():
        env_id = f"foam/{task.name}"
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="foam.sim.env:FoamEnv", kwargs={"task": task.name})
