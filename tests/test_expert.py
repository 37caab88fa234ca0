"""The scripted experts solve every task; their servo tracking stays tight."""

import numpy as np
import pytest

import foam
from foam.sim.rollout import run_expert_episode

SEEDS = (7, 8, 9)
PER_SCENARIO = 8


def _sampled_tasks() -> list[str]:
    """Every task of scenarios with up to 8 tasks; of larger grids, 8 spread over the grid
    (stride n/8, shifted one along per pick, so Cover Markers' 8 hit each arm 4 times and each
    colour and marker twice). benchmarks/expert_table.py runs every task on 50 seeds (docs/benchmark.md)."""
    by_scenario: dict[str, list[str]] = {}
    for task in foam.tasks():
        by_scenario.setdefault(task.scenario, []).append(task.name)
    out = []
    for names in by_scenario.values():
        stride = max(len(names) // PER_SCENARIO, 1)
        out += names if stride == 1 else [names[i * stride + i % stride] for i in range(PER_SCENARIO)]
    return out


# Experts below the bar, measured and described in docs/benchmark.md, by task name: kept in
# the run (not strict) so a fix shows as XPASS. None at present: the drawer-filling experts'
# wrists pressing on the cabinet and the container experts' front-grasp sweep and top-layer
# stall were fixed (docs/benchmark.md, issue 11).
KNOWN_DEFECTS: dict[str, str] = {}


def _cases() -> list:
    return [pytest.param(task, marks=pytest.mark.xfail(reason=KNOWN_DEFECTS[task], strict=False))
            if task in KNOWN_DEFECTS else task for task in _sampled_tasks()]


@pytest.mark.parametrize("task", _cases())
def test_expert_solves_task(task):
    env = foam.make(task, cameras=())
    episodes = [run_expert_episode(env, seed) for seed in SEEDS]
    failures = [(e.seed, e.reason) for e in episodes if not e.success]
    # The experts are ≥ 95 % reliable (the closing note's 100-episode table); 3 seeds may lose one.
    assert len(failures) <= 1, failures
    assert all(e.rms_tracking_error < 0.05 for e in episodes), [e.rms_tracking_error for e in episodes]
    assert all(e.steps_to_success is None or e.steps_to_success < 450 for e in episodes)


def test_expert_is_a_function_of_the_state():
    """The same initial state (from a seed or restored) gives the same expert actions."""
    env = foam.make("pick_right_green_block", cameras=())
    _, info = env.reset(seed=4)
    first = [foam.expert(env).act() for _ in range(1)][0]
    env.reset(seed=123)
    env.reset(options={"initial_state": info["initial_state"]})
    np.testing.assert_array_equal(foam.expert(env).act(), first)


def test_action_noise_perturbs_only_when_asked():
    env = foam.make("open_top_drawer", cameras=())
    env.reset(seed=0)
    clean = foam.expert(env).act()
    noisy = foam.expert(env, action_noise=0.01, noise_seed=1).act()
    assert 0 < np.abs(noisy - clean).max() < 0.1
    np.testing.assert_array_equal(foam.expert(env, action_noise=0.01, noise_seed=1).act(), noisy)
