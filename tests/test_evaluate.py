"""Closed-loop evaluation of a tiny untrained checkpoint: files, seeds, determinism, failures."""

import dataclasses
import json
import os

import imageio_ffmpeg
import numpy as np
import pytest
import torch

import foam
from foam.data.record import record_seed
from foam.evaluate import (
    EVAL_SEED_BASE,
    INSTRUCTIONS_FILE,
    episode_seeds,
    evaluate,
    resolve_checkpoint,
)
from foam.goal.providers import GoalProvider, OracleGoal
from foam.policy.config import PolicyConfig, PolicyFeatures
from foam.policy.language import EMBEDDING_DIM, InstructionTable
from foam.policy.policy import FoamPolicy, NormalizationStats
from foam.report import validate_results
from foam.rollout import Roller
from foam.sim.disturbance import Distractor
from foam.sim.env import FoamEnv

TASKS = ["pick_left_red_block", "open_top_drawer"]
SIZE = (32, 40)  # the smallest image PolicyFeatures accepts
FAST = dict(max_steps=12, videos=0, goal=OracleGoal(steps=30))


def tiny_checkpoint(directory, policy="foam", instructions=True, cameras=("head",)):
    """An untrained policy whose actions stay near the home posture (std 0.05 rad)."""
    torch.manual_seed(0)
    features = PolicyFeatures(cameras=cameras, image_size=SIZE, chunk_size=8)
    config = dataclasses.replace(
        PolicyConfig.preset(policy, "cpu"), features=features,
        backbone_width=8, token_dim=32, d_model=32, n_heads=4, ffn_dim=64, n_encoder_layers=1,
        n_decoder_layers=1, latent_dim=8, n_posterior_layers=1)
    home = tuple(foam.make(TASKS[0], cameras=()).unwrapped.sim.home_action())
    stats = NormalizationStats(home, (0.05,) * 14, home, (0.05,) * 14)
    FoamPolicy(config, stats, load_backbone_weights=False).save_pretrained(directory)
    if instructions:
        rng = np.random.default_rng(0)
        vectors = rng.normal(size=(len(foam.tasks()), EMBEDDING_DIM)).astype(np.float32)
        vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
        table = {task.instruction: vector for task, vector in zip(foam.tasks(), vectors)}
        InstructionTable(table).save(directory / INSTRUCTIONS_FILE)
    return directory


class FlatGoal(GoalProvider):
    """A grey goal image: unlike the oracle, it steps no env of its own, so ``actions`` holds
    the evaluated env's actions only, whatever the oracle's cache holds."""

    name = "flat"

    def goal_for(self, env, seed):
        return np.full((*SIZE, 3), 128, np.uint8)


ACTIONS_ONLY = {**FAST, "goal": FlatGoal()}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt"))


def test_results_validate_with_per_episode_seeds_and_files(checkpoint, tmp_path):
    run = evaluate(checkpoint, TASKS, 2, tmp_path, **{**FAST, "videos": 1})
    results = json.loads((tmp_path / "results.json").read_text())
    assert validate_results(results) == [] and results == run.to_dict()
    for task in TASKS:
        entry = results["tasks"][task]
        assert entry["trials"] == 2
        assert [e["seed"] for e in entry["episodes"]] == episode_seeds(0, 2)
        for episode in entry["episodes"]:
            assert episode["success"] is False and episode["steps"] == FAST["max_steps"]
            assert episode["reason"].startswith("not solved in 12 steps")
            assert episode["goal_expert_success"] in (True, False)
    assert set(results["categories"]) == {"block", "cabinet"}
    config = results["config"]
    assert config["goal"] == {"name": "oracle", "steps": 30}
    assert (config["agg_range"], config["agg_lambda"], config["query_every"]) == (100, 0.01, 1)
    assert (config["seed"], config["seed_base"], config["disturbance"]) == (0, EVAL_SEED_BASE, None)
    assert config["image_size"] == list(SIZE) and config["checkpoint"] == str(checkpoint)
    assert "| block |" in (tmp_path / "results.md").read_text()
    assert (tmp_path / "results.png").read_bytes().startswith(b"\x89PNG")
    # One video, of the first task's first trial: every step plus the initial frame.
    assert [p.name for p in run.videos] == [f"{TASKS[0]}_seed{EVAL_SEED_BASE}.mp4"]
    assert results["tasks"][TASKS[0]]["episodes"][0]["video"] == f"videos/{run.videos[0].name}"
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(run.videos[0]))
    assert frames == FAST["max_steps"] + 1


def test_same_seed_same_results_and_actions(checkpoint, tmp_path, actions):
    evaluate(checkpoint, TASKS[:1], 2, tmp_path / "a", **ACTIONS_ONLY)
    first = list(actions)
    actions.clear()
    evaluate(checkpoint, TASKS[:1], 2, tmp_path / "b", **ACTIONS_ONLY)
    assert (tmp_path / "a" / "results.json").read_text() == (tmp_path / "b" / "results.json").read_text()
    assert len(first) == len(actions) == 2 * FAST["max_steps"]
    for a, b in zip(first, actions):
        np.testing.assert_array_equal(a, b)
    # The policy is in the loop: another seed is another scene and other actions.
    actions.clear()
    other = evaluate(checkpoint, TASKS[:1], 2, tmp_path / "c", seed=5, **ACTIONS_ONLY)
    assert [e["seed"] for e in other.results["tasks"][TASKS[0]]["episodes"]] == episode_seeds(5, 2)
    assert not np.array_equal(np.stack(first), np.stack(actions))


def test_aggregation_settings_change_the_actions(checkpoint, tmp_path, actions):
    evaluate(checkpoint, TASKS[:1], 1, tmp_path / "a", **ACTIONS_ONLY)
    blended = np.stack(actions)
    actions.clear()
    run = evaluate(checkpoint, TASKS[:1], 1, tmp_path / "b", agg_range=1, query_every=4, **ACTIONS_ONLY)
    assert run.results["config"]["agg_range"] == 1 and run.results["config"]["query_every"] == 4
    assert not np.array_equal(blended, np.stack(actions))
    with pytest.raises(ValueError, match="agg_range"):
        evaluate(checkpoint, TASKS[:1], 1, tmp_path / "c", agg_range=0, **ACTIONS_ONLY)


def test_bf16_autocast(checkpoint, tmp_path):
    run = evaluate(checkpoint, TASKS[:1], 1, tmp_path, bf16=True, **FAST)
    (episode,) = run.results["tasks"][TASKS[0]]["episodes"]
    assert run.results["config"]["bf16"] is True and episode["steps"] == FAST["max_steps"]


def test_two_workers_give_the_same_results(checkpoint, tmp_path):
    one = evaluate(checkpoint, TASKS[:1], 2, tmp_path / "one", **FAST)
    two = evaluate(checkpoint, TASKS[:1], 2, tmp_path / "two", workers=2, **FAST)
    assert two.results["tasks"] == one.results["tasks"]
    assert two.results["config"]["workers"] == 2


def test_eval_seeds_never_overlap_recording_seeds():
    recorded = {record_seed(base, index, attempt)
                for base in range(0, 1000, 7) for index in range(2000) for attempt in range(10)}
    assert min(episode_seeds(0, 1)) > max(recorded)
    with pytest.raises(ValueError, match="seed >= 0"):
        episode_seeds(-1, 3)


def test_unstable_physics_is_a_recorded_failure(checkpoint, tmp_path, monkeypatch):
    step = FoamEnv.step
    unstable_seed = EVAL_SEED_BASE + 1

    def blowing_up(self, action):
        observation, reward, terminated, truncated, info = step(self, action)
        if self._seed == unstable_seed and info["step"] == 3:
            info["unstable"], terminated = True, True
        return observation, reward, terminated, truncated, info

    monkeypatch.setattr(FoamEnv, "step", blowing_up)
    run = evaluate(checkpoint, TASKS[:1], 3, tmp_path, **FAST)
    episodes = run.results["tasks"][TASKS[0]]["episodes"]
    assert [e["seed"] for e in episodes] == episode_seeds(0, 3)  # the run went on
    assert episodes[1]["success"] is False and episodes[1]["steps"] == 3
    assert episodes[1]["reason"] == "physics became unstable at step 3"
    assert episodes[0]["steps"] == episodes[2]["steps"] == FAST["max_steps"]
    assert validate_results(run.results) == []


def test_a_raising_rollout_is_a_recorded_failure(checkpoint, tmp_path, monkeypatch):
    predict = Roller.predict

    def failing(self, observation, inputs):
        if self.aggregator.last_query_step == 4:
            raise FloatingPointError("policy produced NaN")
        return predict(self, observation, inputs)

    monkeypatch.setattr(Roller, "predict", failing)
    run = evaluate(checkpoint, TASKS[:1], 2, tmp_path, **{**FAST, "videos": 1})
    for episode in run.results["tasks"][TASKS[0]]["episodes"]:
        assert episode["success"] is False
        assert episode["reason"] == "rollout raised FloatingPointError at step 5: policy produced NaN"
    assert run.videos and run.videos[0].is_file()  # the partial rollout is still watchable


def test_distractor_run_is_reported_separately(checkpoint, tmp_path):
    run = evaluate(checkpoint, TASKS, 1, tmp_path, disturbance=Distractor(at_step=5), **FAST)
    assert run.results_json.name == "results_distractor.json"
    assert not (tmp_path / "results.json").exists()
    assert {p.name for p in tmp_path.iterdir()} >= {"results_distractor.md", "results_distractor.png"}
    assert run.results["config"]["disturbance"]["kind"] == "distractor"
    assert run.results["config"]["disturbance"]["at_step"] == 5
    for task in TASKS:
        (episode,) = run.results["tasks"][task]["episodes"]
        assert episode["disturbance"]["applied"] is True and episode["disturbance"]["step"] == 5


def test_snatch_is_refused_for_tasks_without_a_movable_object(checkpoint, tmp_path):
    with pytest.raises(ValueError, match="open_top_drawer.*no movable object"):
        evaluate(checkpoint, ["open_top_drawer"], 1, tmp_path, disturbance="snatch", **FAST)
    assert not list(tmp_path.iterdir())


def test_goal_provider_must_fit_the_policy(checkpoint, tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="goal-conditioned"):
        evaluate(checkpoint, TASKS[:1], 1, tmp_path, **{**FAST, "goal": "none"})
    # A language-only policy never runs the oracle, whatever was asked for.
    language_only = tiny_checkpoint(tmp_path / "mt_act", policy="mt_act")
    monkeypatch.setattr(OracleGoal, "goal_for", lambda *args: pytest.fail("oracle ran"))
    run = evaluate(language_only, TASKS[:1], 1, tmp_path / "out", **FAST)
    assert run.results["config"]["goal"] == {"name": "none"}


def test_wrist_cameras_and_a_larger_render_size(tmp_path):
    two_cameras = tiny_checkpoint(tmp_path / "wrist", cameras=("left_wrist", "head"))
    run = evaluate(two_cameras, TASKS[:1], 1, tmp_path / "out", render_size=(64, 80), **FAST)
    (episode,) = run.results["tasks"][TASKS[0]]["episodes"]
    assert episode["steps"] == FAST["max_steps"] and episode["reason"].startswith("not solved")
    assert run.results["config"]["render_size"] == [64, 80]
    assert run.results["config"]["cameras"] == ["left_wrist", "head"]


def test_missing_instruction_table_embeds_on_the_fly(tmp_path, monkeypatch):
    from foam.policy import language

    embedded = []

    def fake_embed(text):
        embedded.append(text)
        return np.full(EMBEDDING_DIM, EMBEDDING_DIM ** -0.5, np.float32)

    monkeypatch.setattr(language, "embed_instruction", fake_embed)
    bare = tiny_checkpoint(tmp_path / "bare", instructions=False)
    evaluate(bare, TASKS[:1], 2, tmp_path / "out", **FAST)
    assert embedded == ["Pick the left red block"]  # once, then from the table


def test_training_folder_resolves_to_its_last_checkpoint(checkpoint, tmp_path):
    steps = tmp_path / "run" / "checkpoints"
    (steps / "20").mkdir(parents=True)
    for name in os.listdir(checkpoint):
        os.symlink(checkpoint / name, steps / "20" / name)
    os.symlink("20", steps / "last")
    assert resolve_checkpoint(tmp_path / "run") == (steps / "20").resolve()
    assert resolve_checkpoint(steps / "20") == steps / "20"
    (steps / "last").unlink()
    (steps / "last").write_text("20\n")  # file systems without links
    assert resolve_checkpoint(tmp_path / "run") == steps / "20"
    with pytest.raises(FileNotFoundError, match="neither a checkpoint folder"):
        resolve_checkpoint(tmp_path)
