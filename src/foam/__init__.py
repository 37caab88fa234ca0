"""FoAM: foresight-augmented multi-task imitation learning — benchmark, data, policies.

The public API: ``tasks()``, ``make(name, **options)``, ``expert(env)``,
``register_scenario(...)`` (docs/custom_scenario.md); every task is also a gymnasium id
``foam/<task>``. Importing foam loads neither torch nor diffusers.
"""

from __future__ import annotations

from foam.sim.render import ensure_gl_backend

ensure_gl_backend()  # must precede the first `import mujoco`

from foam.sim.registry import get_task, register_gymnasium, register_scenario, select_tasks  # noqa: E402
from foam.sim.registry import tasks as _registry_tasks  # noqa: E402

__version__ = "0.1.0"


def tasks():
    """All task specs (name, scenario, category, arms, instruction, params)."""
    return _registry_tasks()


def make(name: str, **options):
    """A gymnasium Env for task ``name``; options as in :class:`foam.sim.env.FoamEnv`."""
    from foam.sim.env import FoamEnv

    return FoamEnv(name, **options)


def expert(env, action_noise: float = 0.0, noise_seed: int | None = None):
    """The scripted expert for ``env``'s task from its current (just reset) state.

    ``expert(env).act()`` returns the next action; call it once per ``env.step``.
    """
    from foam.sim.expert import Expert

    env = env.unwrapped
    plan = env.scenario.plan(env.sim, env.task, env.options, env.scene)
    return Expert(env.sim, plan, action_noise=action_noise, noise_seed=noise_seed)


try:
    register_gymnasium()
except ImportError:
    pass  # a broken scenario plugin: named, with its fix, where tasks are first used (foam tasks)

__all__ = ["__version__", "tasks", "make", "expert", "get_task", "select_tasks", "register_scenario"]
