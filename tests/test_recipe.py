"""The cpu recipe's pieces: workspace crop, random-shift augmentation, instruction
normalisation, wrist cameras from record to eval, and training/evaluation consistency."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from foam.cli import UsageError, parse_overrides
from foam.data.dataset import EpisodeDataset, crop_box, resize_frames
from foam.data.episode import read_episode, read_info
from foam.data.record import record
from foam.evaluate import INSTRUCTIONS_FILE, evaluate
from foam.goal.providers import OracleGoal
from foam.policy.augment import drop_instructions, random_shift
from foam.policy.config import POLICIES, PolicyConfig, PolicyFeatures
from foam.policy.language import EMBEDDING_DIM, InstructionTable
from foam.policy.policy import FoamPolicy, NormalizationStats
from foam.rollout import Roller, RolloutSettings
from foam.train import DATASET_FILE

torch.set_num_threads(1)

TASK = "pick_left_red_block"
GOAL_POLICIES = [name for name in POLICIES if PolicyConfig.preset(name, "cpu").goal_image]
RECORD_SIZE = (48, 64)
CROP = (0.25, 0.125, 0.5, 0.75)


# --- crop geometry ---------------------------------------------------------------------------

def test_crop_box_is_the_same_region_at_every_render_size():
    assert crop_box((240, 320), CROP) == (60, 180, 40, 280)
    assert crop_box((480, 640), CROP) == (120, 360, 80, 560)
    assert crop_box((96, 128), CROP) == (24, 72, 16, 112)
    with pytest.raises(ValueError, match="empty"):
        crop_box((8, 8), (0.5, 0.5, 0.01, 0.01))


def test_resize_with_crop_is_crop_then_resize():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, 240, 320, 3), dtype=np.uint8)
    cropped = resize_frames(frames, (60, 120), CROP)
    assert np.array_equal(cropped, resize_frames(frames[:, 60:180, 40:280], (60, 120)))
    # A crop at the policy's own size is only a cut, no filtering.
    assert np.array_equal(resize_frames(frames, (120, 240), CROP), frames[:, 60:180, 40:280])


@pytest.mark.parametrize("crop", [(0.5, 0.0, 0.6, 0.5), (0, 0, 0, 1), (-0.1, 0, 0.5, 0.5), (0, 0, 1)])
def test_features_refuse_a_crop_outside_the_frame(crop):
    with pytest.raises(ValueError, match="crop"):
        PolicyFeatures(crop=crop)


def test_goal_difference_needs_the_head_camera_and_survives_the_round_trip():
    with pytest.raises(ValueError, match="goal_difference"):
        PolicyFeatures(cameras=("left_wrist",), goal_difference=True)
    config = PolicyConfig.preset("foam", "cpu_precise")
    config = dataclasses.replace(config, features=dataclasses.replace(config.features, goal_difference=True))
    assert PolicyConfig.from_json(config.to_json()).features.goal_difference is True
    # Checkpoints written before the field existed read back without it.
    data = config.to_dict()
    del data["features"]["goal_difference"]
    assert PolicyConfig.from_dict(data).features.goal_difference is False


def test_crop_survives_the_config_round_trip():
    config = dataclasses.replace(PolicyConfig.preset("foam", "cpu"),
                                 features=PolicyFeatures(image_size=(64, 128), crop=CROP))
    again = PolicyConfig.from_json(config.to_json())
    assert again == config and again.features.crop == CROP


def test_cli_overrides_parse_json_values_and_feature_fields():
    overrides = parse_overrides(["image_shift=4", "features.crop=[0.25,0.125,0.5,0.75]",
                                 "instruction_norm=true", "features.image_size=[64,128]"])
    assert overrides == {"image_shift": 4, "instruction_norm": True,
                         "features": {"crop": list(CROP), "image_size": [64, 128]}}
    for bad in (["image_shift"], ["trunk.x=1"]):
        with pytest.raises(UsageError):
            parse_overrides(bad)


# --- augmentation ----------------------------------------------------------------------------

def test_random_shift_moves_every_image_of_a_sample_together_and_repeats_under_a_seed():
    rng = np.random.default_rng(1)
    images = torch.from_numpy(rng.random((5, 2, 3, 16, 20), dtype=np.float32))
    goal = images[:, 0] * 0.5
    a = random_shift(images, goal, 3, torch.Generator().manual_seed(7))
    b = random_shift(images, goal, 3, torch.Generator().manual_seed(7))
    c = random_shift(images, goal, 3, torch.Generator().manual_seed(8))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[0], c[0])
    shifted, shifted_goal = a
    assert shifted.shape == images.shape and shifted_goal.shape == goal.shape
    assert torch.equal(shifted[:, 0] * 0.5, shifted_goal)  # the goal moved with camera 0
    padded = torch.nn.functional.pad(images.flatten(0, 1), (3,) * 4, mode="replicate")
    padded = padded.unflatten(0, (5, 2))
    for sample in range(5):  # each result is a window of the padded frames within +-3 px
        windows = [padded[sample, :, :, dy:dy + 16, dx:dx + 20]
                   for dy in range(7) for dx in range(7)]
        assert any(torch.equal(shifted[sample], w) for w in windows)
    assert random_shift(images, None, 0)[0] is images


def _tiny_config(policy: str, **changes) -> PolicyConfig:
    causal = PolicyConfig.preset(policy, "cpu").trunk == "causal"
    features = PolicyFeatures(image_size=(32, 40), chunk_size=4 if causal else 8)
    small = dict(backbone_width=8, token_dim=32, d_model=32, n_heads=4, ffn_dim=64,
                 n_decoder_layers=1, latent_dim=8)
    if not causal:
        small.update(n_encoder_layers=1, n_posterior_layers=1)
    return dataclasses.replace(PolicyConfig.preset(policy, "cpu"), features=features,
                               **small, **changes)


def _batch(config: PolicyConfig, size: int = 4) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(3)
    f = config.features
    h, w = f.image_size
    return {
        "images": torch.rand(size, len(f.cameras), 3, h, w, generator=generator),
        "qpos": torch.randn(size, f.state_dim, generator=generator),
        "goal_image": torch.rand(size, 3, h, w, generator=generator),
        "instruction_embedding": torch.nn.functional.normalize(
            torch.randn(size, EMBEDDING_DIM, generator=generator), dim=-1),
        "action": torch.randn(size, f.chunk_size, f.action_dim, generator=generator),
        "action_pad": torch.zeros(size, f.chunk_size, dtype=torch.bool),
        "goal_index": torch.full((size,), f.chunk_size - 1),
    }


def _identity_stats(features: PolicyFeatures) -> NormalizationStats:
    return NormalizationStats.identity(features)


def test_shift_changes_the_training_loss_only():
    plain_config = _tiny_config("foam", image_shift=0)
    shifted_config = dataclasses.replace(plain_config, image_shift=4)
    torch.manual_seed(0)
    plain = FoamPolicy(plain_config, _identity_stats(plain_config.features))
    shifted = FoamPolicy(shifted_config, _identity_stats(shifted_config.features))
    shifted.load_state_dict(plain.state_dict())
    batch = _batch(plain_config)
    # Inference and validation (eval mode) see the frames as they are.
    assert torch.equal(plain.predict_chunk(batch), shifted.predict_chunk(batch))
    plain.eval(), shifted.eval()
    torch.manual_seed(5)
    eval_plain = plain(batch)[0]
    torch.manual_seed(5)
    assert torch.equal(eval_plain, shifted(batch)[0])
    plain.train(), shifted.train()
    torch.manual_seed(5)
    train_plain = plain(batch)[0]
    torch.manual_seed(5)
    train_shifted = shifted(batch)[0]
    torch.manual_seed(5)
    assert not torch.equal(train_plain, train_shifted)
    assert torch.equal(train_shifted, shifted(batch)[0])  # the global seed decides the shifts


# --- instruction dropout ---------------------------------------------------------------------

def test_instruction_dropout_zeroes_whole_samples_and_repeats_under_a_seed():
    embedding = torch.randn(4000, EMBEDDING_DIM)
    dropped = drop_instructions(embedding, 0.3, torch.Generator().manual_seed(1))
    zeroed = (dropped == 0).all(-1)
    kept = (dropped == embedding).all(-1)
    assert bool((zeroed | kept).all())  # a sample loses all of its instruction or none of it
    assert 0.27 < zeroed.float().mean().item() < 0.33
    assert torch.equal(dropped, drop_instructions(embedding, 0.3, torch.Generator().manual_seed(1)))
    assert drop_instructions(embedding, 0.0) is embedding


def test_instruction_dropout_changes_the_training_loss_only():
    plain_config = _tiny_config("foam")
    dropping_config = dataclasses.replace(plain_config, instruction_dropout=0.5)
    torch.manual_seed(0)
    plain = FoamPolicy(plain_config, _identity_stats(plain_config.features))
    dropping = FoamPolicy(dropping_config, _identity_stats(dropping_config.features))
    dropping.load_state_dict(plain.state_dict())
    batch = _batch(plain_config, size=16)
    assert torch.equal(plain.predict_chunk(batch), dropping.predict_chunk(batch))
    plain.eval(), dropping.eval()
    torch.manual_seed(5)  # the posterior's sample
    eval_plain = plain(batch)[0]
    torch.manual_seed(5)
    assert torch.equal(eval_plain, dropping(batch)[0])
    plain.train(), dropping.train()
    torch.manual_seed(5)
    train_plain = plain(batch)[0]
    torch.manual_seed(5)
    train_dropping = dropping(batch)[0]
    assert not torch.equal(train_plain, train_dropping)
    with pytest.raises(ValueError, match="instruction_dropout"):
        dataclasses.replace(plain_config, instruction_dropout=1.0)


# --- presets and the query period --------------------------------------------------------------

@pytest.mark.parametrize("policy_name", POLICIES)
def test_cpu_precise_is_the_cpu_preset_with_the_recipe_settings(policy_name):
    cpu = PolicyConfig.preset(policy_name, "cpu")
    precise = PolicyConfig.preset(policy_name, "cpu_precise")
    changed = {f.name for f in dataclasses.fields(cpu) if getattr(cpu, f.name) != getattr(precise, f.name)}
    assert changed == {"image_shift", "start_tolerance", "query_every"}
    assert precise.query_every == min(25, cpu.features.chunk_size)
    assert PolicyConfig.preset(policy_name, "paper").query_every == 1


@pytest.mark.parametrize("policy_name", POLICIES)
def test_cpu_goal_is_cpu_precise_with_the_measured_goal_flags(policy_name):
    precise = PolicyConfig.preset(policy_name, "cpu_precise")
    goal = PolicyConfig.preset(policy_name, "cpu_goal")
    if not precise.goal_image:  # MT-ACT, BAKU: nothing to difference, their instruction kept
        assert goal == precise
        return
    # Exactly what `--preset cpu_precise --set features.goal_difference=true
    # --set instruction_dropout=0.5` built for the rows docs/cpu_recipe.md reports.
    from types import SimpleNamespace

    from foam.cli import parse_overrides
    from foam.train_config import TrainConfig

    data = SimpleNamespace(state_dim=14, action_dim=14)
    flags = parse_overrides(["features.goal_difference=true", "instruction_dropout=0.5"])
    measured = TrainConfig(policy=policy_name, data="d", out="o", preset="cpu_precise",
                           policy_overrides=flags).policy_config(data)
    assert TrainConfig(policy=policy_name, data="d", out="o", preset="cpu_goal").policy_config(data) == measured
    assert goal.features.goal_difference and goal.instruction_dropout == 0.5
    assert PolicyConfig.from_json(goal.to_json()) == goal


def test_query_every_must_fit_the_chunk():
    config = _tiny_config("foam")
    with pytest.raises(ValueError, match="query_every"):
        dataclasses.replace(config, query_every=config.features.chunk_size + 1)
    with pytest.raises(ValueError, match="query_every"):
        dataclasses.replace(config, query_every=0)


# --- instruction normalisation ---------------------------------------------------------------

def test_instruction_stats_round_trip_and_centre_the_embedding():
    config = dataclasses.replace(_tiny_config("mt_act"), instruction_norm=True)
    rng = np.random.default_rng(0)
    embeddings = rng.normal(size=(3, EMBEDDING_DIM)).astype(np.float32)
    stats = _identity_stats(config.features).with_instructions(embeddings)
    assert np.allclose(stats.instruction_mean, embeddings.mean(0), atol=1e-6)
    expected_scale = np.sqrt(((embeddings - embeddings.mean(0)) ** 2).mean())
    assert stats.instruction_scale == pytest.approx(expected_scale, rel=1e-5)
    assert NormalizationStats.from_dict(json.loads(json.dumps(stats.to_dict()))) == stats
    policy = FoamPolicy(config, stats)
    raw = torch.from_numpy(embeddings)
    normalised = policy.normalize_instruction(raw)
    assert torch.allclose(normalised.mean(0), torch.zeros(EMBEDDING_DIM), atol=1e-5)
    assert normalised.square().mean().item() == pytest.approx(1.0, rel=1e-4)
    batch = _batch(config, size=3)
    batch["instruction_embedding"] = raw
    with torch.no_grad():
        core = policy.core.eval()(images=batch["images"], qpos=batch["qpos"],
                                  instruction=normalised).actions
    assert torch.allclose(policy.predict_chunk(batch), core, atol=1e-6)
    # Without the flag the same stats change nothing; with it, missing stats are refused.
    plain = FoamPolicy(dataclasses.replace(config, instruction_norm=False), stats)
    assert plain.normalize_instruction(raw) is raw
    with pytest.raises(ValueError, match="instruction_norm"):
        FoamPolicy(config, _identity_stats(config.features))


def test_a_single_instruction_has_a_floored_scale():
    stats = _identity_stats(PolicyFeatures()).with_instructions(np.ones((1, EMBEDDING_DIM)))
    assert stats.instruction_scale > 0


# --- recorded data: wrist cameras, crop and the training/evaluation paths ---------------------

@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One expert episode with the head and the left wrist camera."""
    out = tmp_path_factory.mktemp("episodes")
    record([TASK], 1, out, image_size=RECORD_SIZE, cameras=("head", "left_wrist"),
           progress=False)
    return sorted(out.glob("*.hdf5"))


def test_wrist_cameras_are_recorded_with_the_scene_that_has_them(recorded):
    episode = read_episode(recorded[0], load_images=True)
    assert set(episode.images) == {"head", "left_wrist"}
    wrist = episode.images["left_wrist"]
    assert wrist.shape == (450, *RECORD_SIZE, 3)
    # The wrist view moves with the gripper: its first and middle frames differ.
    assert np.abs(wrist[0].astype(int) - wrist[200].astype(int)).mean() > 5


def _checkpoint(directory, config, files, table):
    stats_dict = {"qpos": {"mean": [0.0] * 14, "std": [1.0] * 14},
                  "action": {"mean": [0.0] * 14, "std": [1.0] * 14}}
    first = read_episode(files[0], load_images=False)
    stats_dict["qpos"] = {"mean": first.qpos.mean(0).tolist(), "std": [0.3] * 14}
    stats_dict["action"] = {"mean": first.action.mean(0).tolist(), "std": [0.3] * 14}
    stats = NormalizationStats.from_dict(stats_dict).with_instructions(
        table.stack([read_info(files[0]).instruction, "Pick the right red block"]))
    torch.manual_seed(0)
    policy = FoamPolicy(config, stats)
    # Train-mode passes give the batch-norm layers running statistics of their own.
    dataset = EpisodeDataset(files, chunk_size=config.features.chunk_size,
                             image_size=config.features.image_size,
                             instruction_embeddings=table, cameras=config.features.cameras,
                             crop=config.features.crop,
                             goal_difference=config.features.goal_difference)
    batch = torch.utils.data.default_collate([dataset[i] for i in (0, 100, 200, 300)])
    with torch.no_grad():
        for _ in range(3):
            policy(batch)
    policy.eval().save_pretrained(directory)
    table.save(directory / INSTRUCTIONS_FILE)
    (directory / DATASET_FILE).write_text(json.dumps({"image_size": list(RECORD_SIZE)}))
    return policy, dataset


@pytest.mark.parametrize("policy_name", POLICIES)
def test_evaluation_feeds_the_policy_what_training_fed_it(policy_name, recorded, tmp_path):
    """On a training episode's first frame, the evaluator's path (env restored to the episode's
    initial state, oracle goal, instruction table, encode-once goal, resize/crop, stats) predicts
    the chunk that the training forward pass predicts at the latent's prior mean."""
    _check_evaluation_matches_training(policy_name, recorded, tmp_path, goal_difference=False)


@pytest.mark.parametrize("policy_name", GOAL_POLICIES)
def test_evaluation_feeds_the_goal_difference_that_training_fed(policy_name, recorded, tmp_path):
    """The same with the goal fed as its difference from the first head frame: the evaluator
    takes its reference from the rollout's first observation, training from the episode's."""
    _check_evaluation_matches_training(policy_name, recorded, tmp_path, goal_difference=True)


def _check_evaluation_matches_training(policy_name, recorded, tmp_path, goal_difference):
    cameras = ("head", "left_wrist")
    config = _tiny_config(policy_name, instruction_norm=True)
    features = dataclasses.replace(config.features, cameras=cameras, crop=CROP,
                                   goal_difference=goal_difference)
    config = dataclasses.replace(config, features=features)
    table = InstructionTable.build([read_info(recorded[0]).instruction, "Pick the right red block"])
    policy, dataset = _checkpoint(tmp_path, config, recorded, table)
    sample = {k: v[None] for k, v in dataset[0].items()}
    with torch.no_grad():
        c = config
        output = policy.core(
            images=sample["images"], qpos=policy.normalize_qpos(sample["qpos"]),
            instruction=policy.normalize_instruction(sample["instruction_embedding"])
            if c.uses_language else None,
            goal_image=sample["goal_image"] if c.goal_image else None)
    trained = policy.unnormalize_action(output.actions)[0].numpy()

    settings = RolloutSettings(checkpoint=tmp_path, goal=OracleGoal(), disturbance=None,
                               agg_range=1, agg_lambda=0.0, query_every=1, max_steps=450,
                               render_size=RECORD_SIZE, bf16=False, device="cpu", threads=1,
                               video_dir=None, video_suffix="")
    roller = Roller(settings)
    info = read_info(recorded[0])
    env = roller.env(info.task)
    episode = read_episode(recorded[0], load_images=True)
    observation, _ = env.reset(options={"initial_state": episode.initial_state, "seed": info.seed})
    goal = roller.goal.goal_for(env, info.seed)
    for camera in cameras:
        assert np.array_equal(observation["images"][camera], episode.images[camera][0])
    if config.goal_image:
        assert np.array_equal(goal, episode.goal_image)
    inputs = roller.episode_inputs(info.instruction, goal, observation["images"]["head"])
    if goal_difference:
        with pytest.raises(ValueError, match="first_frame"):
            roller.episode_inputs(info.instruction, goal)
        # A wrong reference (the goal itself: no change anywhere) fails the check below.
        wrong = roller.episode_inputs(info.instruction, goal, goal)
        assert np.abs(roller.predict(observation, wrong) - trained).max() > 1e-4
    evaluated = roller.predict(observation, inputs)
    roller.close()
    assert np.abs(evaluated - trained).max() < 1e-4


def test_wrist_cameras_and_crop_flow_from_record_through_train_to_eval(recorded, tmp_path):
    from foam.train import TrainConfig, train

    tiny = _tiny_config("foam")
    overrides = {name: getattr(tiny, name) for name in (
        "backbone_width", "token_dim", "d_model", "n_heads", "ffn_dim", "n_decoder_layers",
        "latent_dim", "n_encoder_layers", "n_posterior_layers")}
    overrides.update(features={"cameras": ["head", "left_wrist"], "image_size": [32, 40],
                               "chunk_size": 8, "crop": list(CROP)},
                     image_shift=2, start_tolerance=0.02, instruction_norm=True,
                     instruction_dropout=0.3, query_every=4)
    result = train(TrainConfig(policy="foam", data=str(recorded[0].parent), out=str(tmp_path / "run"),
                               preset="cpu", steps=2, batch_size=2, val_fraction=0.0,
                               num_workers=0, policy_overrides=overrides))
    checkpoint = FoamPolicy.from_pretrained(result.checkpoint)
    assert checkpoint.config.features.cameras == ("head", "left_wrist")
    assert checkpoint.config.features.crop == CROP and checkpoint.stats.instruction_mean
    run = evaluate(tmp_path / "run", [TASK], 1, tmp_path / "eval", max_steps=5, videos=0,
                   goal=OracleGoal(steps=10))
    assert run.results["config"]["cameras"] == ["head", "left_wrist"]
    assert run.results["tasks"][TASK]["trials"] == 1
    # The query period the policy was trained for is evaluation's default.
    assert run.results["config"]["query_every"] == 4


def test_samples_before_the_robot_moves_target_the_chunk_that_starts_moving(recorded):
    table = InstructionTable.build([read_info(recorded[0]).instruction])
    options = dict(chunk_size=20, image_size=(32, 40), instruction_embeddings=table)
    plain = EpisodeDataset(recorded, **options)
    aligned = EpisodeDataset(recorded, **options, start_tolerance=0.02)
    actions = read_episode(recorded[0], load_images=False).action
    onset = int(np.argmax(np.abs(actions - actions[0]).max(axis=1) > 0.02))
    assert 3 < onset < 40  # min-jerk sets off slowly
    for step in (0, onset - 1):
        sample = aligned[step]
        assert np.allclose(sample["action"].numpy(), actions[onset:onset + 20])
        assert torch.equal(sample["images"], plain[step]["images"])  # observations unchanged
    for step in (onset, onset + 5, 440):
        for key in ("action", "action_pad", "goal_index"):
            assert torch.equal(aligned[step][key], plain[step][key])
    assert np.allclose(plain[0]["action"].numpy(), actions[:20])
    with pytest.raises(ValueError, match="start_tolerance"):
        PolicyConfig(start_tolerance=-1.0)
