"""The task registry: the scenario modules from a literal list, expanded into TaskSpecs.

Scenarios from outside the package join it three ways (docs/custom_scenario.md): an installed
package's entry point in the ``foam.scenarios`` group, the ``FOAM_SCENARIOS`` environment
variable (comma-separated module names or ``.py`` paths, which spawned worker processes
inherit), or ``register_scenario`` in the running process.
"""

from __future__ import annotations

import difflib
import hashlib
import importlib
import importlib.util
import os
import sys
from functools import lru_cache
from pathlib import Path

from foam.sim.scenario import CATEGORIES, Scenario, TaskSpec

# One module per scenario; each exports SCENARIOS (Pick Color Blocks also holds the unseen one).
SCENARIO_MODULES: tuple[str, ...] = (
    "foam.sim.scenarios.pick_blocks",
    "foam.sim.scenarios.transfer_blocks",
    "foam.sim.scenarios.cover_markers",
    "foam.sim.scenarios.open_drawer",
    "foam.sim.scenarios.close_drawer",
    "foam.sim.scenarios.put_in_drawer",
    "foam.sim.scenarios.dual_put_in_drawer",
    "foam.sim.scenarios.locker",
    "foam.sim.scenarios.basket",
    "foam.sim.scenarios.pan",
)


ENTRY_POINT_GROUP = "foam.scenarios"
ENV_VAR = "FOAM_SCENARIOS"
# Scenarios given to register_scenario in this process, in registration order.
_REGISTERED: dict[str, Scenario] = {}


def _module_name(path: Path) -> str:
    """A module name per file, so two scenario files with the same name do not collide."""
    digest = hashlib.sha1(str(path).encode()).hexdigest()[:8]
    return f"foam_user_scenario_{path.stem}_{digest}"


def _import_source(source: str) -> object:
    """A module by dotted name, or by file path when ``source`` ends in ``.py``."""
    try:
        if not source.endswith(".py"):
            return importlib.import_module(source)
        path = Path(source).expanduser().resolve()
        name = _module_name(path)
        if name not in sys.modules:
            spec = importlib.util.spec_from_file_location(name, path)
            if spec is None or not path.is_file():
                raise FileNotFoundError(f"no such file {path}")
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = module  # dataclasses look their module up while it executes
            try:
                spec.loader.exec_module(module)  # type: ignore[union-attr]
            except BaseException:
                del sys.modules[name]
                raise
        return sys.modules[name]
    except Exception as error:
        raise ImportError(f"cannot load scenario module {source!r} ({type(error).__name__}: {error}); "
                          f"fix the module or remove it from {ENV_VAR}") from None


def _as_scenarios(obj: object, source: str) -> list[Scenario]:
    """A module's SCENARIOS, a Scenario, or a sequence of them."""
    obj = getattr(obj, "SCENARIOS", obj)
    items = [obj] if isinstance(obj, Scenario) else list(obj) if isinstance(obj, (list, tuple)) else None
    if not items or not all(isinstance(item, Scenario) for item in items):
        raise ImportError(f"scenario source {source!r} gives no Scenario: export SCENARIOS = (Scenario(...), ...)")
    return items


def _plugin_scenarios() -> list[tuple[str, Scenario]]:
    from importlib.metadata import entry_points

    out = []
    for entry in entry_points(group=ENTRY_POINT_GROUP):
        try:
            loaded = entry.load()
        except Exception as error:
            raise ImportError(f"cannot load the {ENTRY_POINT_GROUP!r} entry point {entry.name} = {entry.value!r} "
                              f"({type(error).__name__}: {error}); fix or uninstall the package") from None
        out += [(entry.value, scenario) for scenario in _as_scenarios(loaded, entry.value)]
    for source in filter(None, (part.strip() for part in os.environ.get(ENV_VAR, "").split(","))):
        out += [(source, scenario) for scenario in _as_scenarios(_import_source(source), source)]
    return out


@lru_cache(maxsize=1)
def _scenarios() -> dict[str, Scenario]:
    found = [(name, s) for name in SCENARIO_MODULES for s in importlib.import_module(name).SCENARIOS]
    found += _plugin_scenarios() + [("register_scenario", s) for s in _REGISTERED.values()]
    out: dict[str, Scenario] = {}
    for source, scenario in found:
        if scenario.name in out and out[scenario.name] is not scenario:
            raise RuntimeError(f"scenario {scenario.name!r} is defined twice (again in {source}); rename one")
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


def _refresh() -> None:
    _scenarios.cache_clear()
    _tasks.cache_clear()


def _env_sources() -> list[str]:
    return [part.strip() for part in os.environ.get(ENV_VAR, "").split(",") if part.strip()]


def register_scenario(source: Scenario | str) -> list[TaskSpec]:
    """Add a scenario to the registry and gymnasium; returns its tasks.

    ``source`` is a ``Scenario`` (this process only) or a module name or ``.py`` path exporting
    ``SCENARIOS``, which is appended to ``FOAM_SCENARIOS`` so that worker processes spawned
    later (record, eval with several workers) load it too.
    """
    env_before, registered_before = os.environ.get(ENV_VAR), dict(_REGISTERED)
    if isinstance(source, Scenario):
        if source.name in _scenarios() and _scenarios()[source.name] is not source:
            raise ValueError(f"a scenario named {source.name!r} already exists; give yours another name")
        _REGISTERED[source.name] = source
        names = {source.name}
    else:
        names = {scenario.name for scenario in _as_scenarios(_import_source(source), source)}
        if source not in _env_sources():
            os.environ[ENV_VAR] = ",".join([*_env_sources(), source])
    _refresh()
    try:
        _tasks()  # a clash of scenario names, task names or instructions fails here
    except (RuntimeError, ImportError):
        _REGISTERED.clear()
        _REGISTERED.update(registered_before)
        if env_before is None:
            os.environ.pop(ENV_VAR, None)
        else:
            os.environ[ENV_VAR] = env_before
        _refresh()
        raise
    register_gymnasium()
    return [task for task in tasks() if task.scenario in names]


def unregister_scenario(name: str) -> None:
    """Remove a scenario added by ``register_scenario`` (tests, notebooks)."""
    import gymnasium

    scenario = get_scenario(name)
    if _REGISTERED.pop(name, None) is None:
        providers = [src for src in _env_sources()
                     if name in {s.name for s in _as_scenarios(_import_source(src), src)}]
        if not providers:
            raise ValueError(f"scenario {name!r} was not added with register_scenario")
        kept = [src for src in _env_sources() if src not in providers]
        if kept:
            os.environ[ENV_VAR] = ",".join(kept)
        else:
            os.environ.pop(ENV_VAR)
    for task in scenario.tasks():
        gymnasium.registry.pop(f"foam/{task.name}", None)
    _refresh()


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
