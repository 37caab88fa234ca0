"""Goal providers: the oracle is the recorder's goal frame, caching, recorded and generated goals."""

import pickle

import numpy as np
import pytest

import foam
from foam.data.episode import episode_files, read_episode, write_episode
from foam.data.record import record
from foam.data.synthetic import synthetic_episode
from foam.goal import providers
from foam.goal.providers import (
    GeneratedGoal,
    GoalUnavailableError,
    NoGoal,
    OracleGoal,
    RecordedGoal,
    make_goal_provider,
)

TASK = "pick_left_red_block"
SIZE = (24, 32)
STEPS = 230  # a shortened episode, long enough for the expert to finish picking


@pytest.fixture(scope="module")
def recorded_episode(tmp_path_factory):
    out = tmp_path_factory.mktemp("recorded")
    record([TASK], 1, out, seed=3, image_size=SIZE, max_steps=STEPS, progress=False)
    return read_episode(episode_files(out)[0], load_images=False)


def test_oracle_goal_is_the_recorded_goal_frame(recorded_episode):
    # An eval env restored to the recorded initial state: the oracle must reproduce exactly
    # the goal image the recorder stored (the last observed head frame of the expert run).
    env = foam.make(TASK, image_size=SIZE)
    env.reset(options={"initial_state": recorded_episode.initial_state, "seed": recorded_episode.seed})
    oracle = OracleGoal(steps=STEPS)
    goal = oracle.goal_for(env, recorded_episode.seed)
    assert goal.dtype == np.uint8 and goal.shape == (*SIZE, 3)
    np.testing.assert_array_equal(goal, recorded_episode.goal_image)
    assert oracle.episode_info(env, recorded_episode.seed) == {"goal_expert_success": True}


def test_oracle_matches_a_manual_expert_run_from_the_same_seed():
    from foam.sim.rollout import run_expert_episode

    steps, seed = 60, 11
    manual = foam.make(TASK, image_size=SIZE, max_steps=steps)
    frames = []
    run_expert_episode(manual, seed, on_step=lambda obs, *_: frames.append(obs["images"]["head"]))
    env = foam.make(TASK, image_size=SIZE)
    env.reset(seed=seed)
    np.testing.assert_array_equal(OracleGoal(steps=steps).goal_for(env, seed), frames[-1])


def test_oracle_caches_per_task_and_initial_state(monkeypatch):
    oracle = OracleGoal(steps=20)
    runs = []
    real = OracleGoal._run_expert

    def counting(self, env, seed):
        runs.append(seed)
        return real(self, env, seed)

    monkeypatch.setattr(OracleGoal, "_run_expert", counting)
    env = foam.make(TASK, image_size=SIZE)
    env.reset(seed=1)
    first = oracle.goal_for(env, 1)
    first[:] = 0  # callers get copies: the cache cannot be corrupted
    again = oracle.goal_for(env, 1)
    assert runs == [1] and again.any()
    env.reset(seed=2)
    other = oracle.goal_for(env, 2)
    assert runs == [1, 2] and not np.array_equal(other, again)

    # Pickled for a worker: settings travel, caches and envs do not.
    clone = pickle.loads(pickle.dumps(oracle))
    assert clone.steps == 20 and not clone._cache and not clone._envs


def test_oracle_needs_a_reset_env():
    with pytest.raises(RuntimeError, match="reset"):
        OracleGoal(steps=5).goal_for(foam.make(TASK, cameras=()), 0)


def test_none_gives_no_goal():
    assert NoGoal().goal_for(None, 0) is None
    assert make_goal_provider("none").to_dict() == {"name": "none"}


def test_recorded_goal_picks_an_episode_of_the_task_by_seed(tmp_path):
    rng = np.random.default_rng(0)
    goals = []
    for index in range(3):
        episode = synthetic_episode(rng, length=5, image_size=SIZE, task=TASK, seed=index)
        write_episode(tmp_path / f"{TASK}_ep{index:05d}.hdf5", episode)
        goals.append(episode.goal_image)
    provider = make_goal_provider("recorded", tmp_path)
    env = foam.make(TASK, cameras=())
    for seed in (0, 4, 8):
        np.testing.assert_array_equal(provider.goal_for(env, seed), goals[seed % 3])
    assert provider.episode_info(env, 4) == {"goal_episode": f"{TASK}_ep00001.hdf5"}
    provider.check([TASK])
    with pytest.raises(ValueError, match="no episode of open_top_drawer"):
        provider.check([TASK, "open_top_drawer"])
    clone = pickle.loads(pickle.dumps(provider))
    np.testing.assert_array_equal(clone.goal_for(env, 2), goals[2])


def test_recorded_goal_needs_episodes(tmp_path):
    with pytest.raises(FileNotFoundError, match="no episode files"):
        RecordedGoal(tmp_path)
    with pytest.raises(ValueError, match="needs a source"):
        make_goal_provider("recorded")


def test_generated_goal_needs_an_imagination_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="needs --goal-source: an imagination checkpoint"):
        make_goal_provider("generated")
    with pytest.raises(ValueError, match="is not an imagination checkpoint folder"):
        make_goal_provider("generated", tmp_path)


def test_generated_goal_delegates_to_the_imagine_module(monkeypatch):
    import sys
    import types

    class Imagined(providers.GoalProvider):
        name = "imagined"

        def goal_for(self, env, seed):
            return np.full((*SIZE, 3), seed, np.uint8)

    module = types.ModuleType("foam.goal.imagine")
    module.load_provider = lambda model: Imagined()
    monkeypatch.setitem(sys.modules, "foam.goal.imagine", module)
    provider = GeneratedGoal("some/model")
    assert provider.goal_for(None, 7)[0, 0, 0] == 7
    assert provider.to_dict() == {"name": "generated", "model": "some/model"}


def test_unknown_provider_lists_the_known_ones():
    with pytest.raises(ValueError, match="known: oracle, none, recorded, generated"):
        make_goal_provider("psychic")
    with pytest.raises(ValueError, match="takes no source"):
        make_goal_provider("oracle", "somewhere")
