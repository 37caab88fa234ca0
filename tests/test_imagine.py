"""Goal imagination: pairs, the small and the pretrained model, exact resume, metrics, the
generated goal provider in `foam eval`, imagined training goals, one-line errors."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from test_evaluate import FAST, TASKS, tiny_checkpoint

from foam.cli import main
from foam.data.dataset import EpisodeDataset, camera_view
from foam.data.episode import write_episode
from foam.data.synthetic import synthetic_episode
from foam.goal.imagine import ImaginedGoal, ImaginedGoals
from foam.goal.imagine.config import ImagineConfig
from foam.goal.imagine.metrics import generation_seed, psnr, sibling_correct, ssim
from foam.goal.imagine.model import load_imaginer
from foam.goal.imagine.pairs import load_pairs, split_pairs
from foam.goal.imagine.training import train_imagination
from foam.goal.providers import make_goal_provider

SIZE = (16, 24)
TINY = dict(image_size=SIZE, channels=(16, 32), vae_channels=(8, 16), vae_steps=3, batch_size=4,
            holdout_fraction=0.34, sample_steps=2)
TASK_NAMES = ("open_top_drawer", "open_middle_drawer")


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """Two sibling tasks x three seeds of synthetic episodes whose goal depends on the task."""
    folder = tmp_path_factory.mktemp("episodes")
    rng = np.random.default_rng(0)
    for task_index, task in enumerate(TASK_NAMES):
        for seed in range(3):
            episode = synthetic_episode(rng, length=3, image_size=(24, 32), task=task,
                                        instruction=f"Open the cabinet {task.split('_')[1]} drawer",
                                        scenario="open_drawer", category="cabinet", seed=seed)
            goal = episode.images["head"][0].copy()
            goal[:, 16 * task_index:16 * task_index + 16] = 255  # the task's own "drawer"
            episode.images["head"][-1] = goal
            episode = dataclasses.replace(episode, goal_image=goal)
            write_episode(folder / f"{task}_ep{seed:05d}.hdf5", episode)
    return folder


@pytest.fixture(scope="module")
def small_run(episodes, tmp_path_factory):
    out = tmp_path_factory.mktemp("imagine") / "run"
    train_imagination([episodes], out, 4, ImagineConfig(**TINY), save_every=2, progress=False)
    return out


def test_pairs_hold_out_whole_scenes_and_read_jsonl(episodes, tmp_path):
    import imageio.v3 as iio

    pairs = load_pairs([episodes], SIZE)
    assert len(pairs) == 6 and pairs.sources.shape == (6, *SIZE, 3)
    middle = pairs.tasks.index("open_middle_drawer")
    np.testing.assert_array_equal(pairs.targets[middle, :, 13:], 255)  # its half lit, resized
    assert pairs.targets[middle, :, :11].max() < 255
    train, held = split_pairs(pairs, 0.34, seed=0)
    held_seeds = {pairs.seeds[i] for i in held}
    # One scene (seed) held out for every task at once.
    assert len(held_seeds) == 1 and len(held) == 2
    assert not held_seeds & {pairs.seeds[i] for i in train}
    image = np.zeros((20, 30, 3), np.uint8)
    iio.imwrite(tmp_path / "a.png", image)
    iio.imwrite(tmp_path / "b.png", image + 200)
    (tmp_path / "pairs.jsonl").write_text(
        json.dumps({"input": "a.png", "edited": "b.png", "instruction": "brighten"}) + "\n")
    external = load_pairs([tmp_path / "pairs.jsonl"], SIZE)
    assert external.instructions == ("brighten",) and external.seeds == (None,)
    assert external.targets.shape == (1, *SIZE, 3) and int(external.targets.min()) == 200
    assert split_pairs(external, 0.34, 0) == ([0], [])  # external pairs always train
    (tmp_path / "bad.jsonl").write_text('{"input": "a.png"}\n')
    with pytest.raises(ValueError, match="line 1 is not an"):
        load_pairs([tmp_path / "bad.jsonl"], SIZE)


def _fixed_loss(model, pairs, seed=0):
    generator = torch.Generator().manual_seed(seed)
    sources, targets = model.encode_images(pairs.sources), model.encode_images(pairs.targets)
    with torch.no_grad():
        return float(np.mean([model.loss(sources, targets, model.encode_text(pairs.instructions),
                                         generator).item() for _ in range(4)]))


@pytest.mark.parametrize("kind,space", [("regression", "pixel"), ("diffusion", "latent")])
def test_training_lowers_the_loss(episodes, tmp_path, kind, space):
    config = ImagineConfig(**{**TINY, "kind": kind, "space": space, "lr": 3e-3, "vae_steps": 20})
    out = tmp_path / "run"
    train_imagination([episodes], out, 0, config, progress=False)
    pairs = load_pairs([episodes], SIZE)
    before = _fixed_loss(load_imaginer(out), pairs)
    train_imagination([episodes], out, 40, resume=True, save_every=40, progress=False)
    after = _fixed_loss(load_imaginer(out), pairs)
    assert after < 0.9 * before, (before, after)


def test_resume_is_exact(episodes, small_run, tmp_path):
    out = tmp_path / "halves"
    train_imagination([episodes], out, 2, ImagineConfig(**TINY), progress=False)
    train_imagination([episodes], out, 4, resume=True, progress=False)
    whole, halves = load_imaginer(small_run), load_imaginer(out)
    for (name, a), (_, b) in zip(whole.state_dict().items(), halves.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    log = [json.loads(line)["step"] for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert log == [1, 2, 3, 4] or log == [2, 4]
    with pytest.raises(FileExistsError, match="--resume"):
        train_imagination([episodes], out, 4, ImagineConfig(**TINY), progress=False)


def test_generation_is_seeded_and_sized(small_run, episodes):
    model = load_imaginer(small_run)
    pairs = load_pairs([episodes], (24, 32))  # any input size: the model resizes
    first = model.generate(pairs.sources[:2], pairs.instructions[:2], [1, 2])
    again = model.generate(pairs.sources[:2], pairs.instructions[:2], [1, 2])
    other = model.generate(pairs.sources[:2], pairs.instructions[:2], [3, 4])
    assert first.shape == (2, *SIZE, 3) and first.dtype == np.uint8
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)


def test_metrics_on_constructed_images():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (2, 32, 40, 3), dtype=np.uint8)
    noise = rng.integers(-1, 2, image.shape)
    slightly, noisy = (np.clip(image.astype(int) + k * noise, 0, 255).astype(np.uint8) for k in (10, 60))
    assert np.all(np.isinf(psnr(image, image)))
    assert np.allclose(ssim(image, image), 1.0)
    assert np.all(ssim(noisy, image) < ssim(slightly, image)) and np.all(ssim(slightly, image) < 1)
    assert np.all(psnr(noisy, image) < psnr(slightly, image))
    np.testing.assert_allclose(ssim(noisy, image), ssim(image, noisy))
    left = np.zeros((1, 24, 32, 3), np.uint8)
    left[:, :, :16] = 255
    right = left[:, :, ::-1].copy()
    guess = left.copy()
    guess[:, :2] = 0  # a blemish: still clearly the left one
    assert sibling_correct(guess, left, [right]) == [True]
    assert sibling_correct(guess, right, [left]) == [False]
    assert sibling_correct(guess, left, [right[:0]]) == [None]


def test_eval_reports_model_and_baselines(small_run, episodes, tmp_path, capsys):
    assert main(["imagine", "eval", str(small_run), "--data", str(episodes), "--json",
                 "--grid", str(tmp_path / "grid.png")]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["held_out"] == 2 and set(report["methods"]) == {"model", "first_frame", "task_mean"}
    # The task's mean training goal shows its own half lit: it must pick the right sibling.
    assert report["methods"]["task_mean"]["sibling_accuracy"] == 1.0
    assert report["methods"]["first_frame"]["psnr"] < report["methods"]["task_mean"]["psnr"]
    assert (tmp_path / "grid.png").read_bytes().startswith(b"\x89PNG")


def test_generated_goals_flow_through_foam_eval(small_run, tmp_path):
    from foam.evaluate import evaluate

    checkpoint = tiny_checkpoint(tmp_path / "policy")
    fast = {key: value for key, value in FAST.items() if key != "goal"}
    run = evaluate(checkpoint, TASKS[1:], 2, tmp_path / "eval", goal="generated",
                   goal_source=str(small_run), **fast)
    results = run.to_dict()
    assert results["config"]["goal"]["name"] == "generated"
    assert results["config"]["goal"]["model"] == str(small_run.resolve() / "checkpoints" / "000004")
    seeds = [e["goal_seed"] for e in results["tasks"][TASKS[1]]["episodes"]]
    instruction = results["tasks"][TASKS[1]]["instruction"] if "instruction" in results["tasks"][TASKS[1]] else None
    assert len(set(seeds)) == 2
    if instruction is not None:
        assert seeds[0] == generation_seed(instruction, results["tasks"][TASKS[1]]["episodes"][0]["seed"])
    # The provider imagines from the env's first head frame, the same goal for the same seed.
    import foam

    env = foam.make(TASKS[1], image_size=(32, 40))
    provider = make_goal_provider("generated", small_run)
    env.reset(seed=5)
    first = provider.goal_for(env, 5)
    env.reset(seed=5)
    assert np.array_equal(first, ImaginedGoal(small_run).goal_for(env, 5)) and first.shape == (*SIZE, 3)


def test_deploy_first_view_gets_an_imagined_goal(small_run):
    """`foam deploy --goal generated:RUN` on a real arm hands the provider its first view."""
    from types import SimpleNamespace

    from foam.robot.deploy import _FirstView

    frame = np.random.default_rng(0).integers(0, 256, (24, 32, 3), dtype=np.uint8)
    view = _FirstView(SimpleNamespace(images={"head": frame}), "Open the cabinet top drawer", "xarm")
    goal = make_goal_provider("generated", small_run).goal_for(view, 3)
    expected = load_imaginer(small_run).generate(frame[None], ["Open the cabinet top drawer"],
                                                 [generation_seed("Open the cabinet top drawer", 3)])[0]
    np.testing.assert_array_equal(goal, expected)


def test_training_on_imagined_goals_uses_them(small_run, episodes):
    from foam.data.episode import episode_files
    from foam.policy.language import InstructionTable

    goals = ImaginedGoals(small_run)
    files = episode_files(episodes)
    goals.prepare(files)
    table = InstructionTable({text: np.ones(384, np.float32) for text in
                              ("Open the cabinet top drawer", "Open the cabinet middle drawer")})
    options = dict(chunk_size=2, image_size=(8, 12), instruction_embeddings=table)
    imagined = EpisodeDataset(files, goal_source=goals, **options)
    recorded = EpisodeDataset(files, **options)
    expected = camera_view(goals(files[0])[None], "head", (8, 12), None)[0]
    got = (imagined[0]["goal_image"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    np.testing.assert_array_equal(got, expected)
    assert not torch.equal(imagined[0]["goal_image"], recorded[0]["goal_image"])


def _tiny_pix2pix(folder):
    """A randomly initialised InstructPix2Pix pipeline in the public layout (no download)."""
    from diffusers import (AutoencoderKL, DDPMScheduler, StableDiffusionInstructPix2PixPipeline,
                           UNet2DConditionModel)
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    torch.manual_seed(0)
    letters = [chr(c) for c in range(ord("a"), ord("z") + 1)]
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for token in letters + [f"{c}</w>" for c in letters]:
        vocab[token] = len(vocab)
    (folder / "tok").mkdir(parents=True)
    (folder / "tok" / "vocab.json").write_text(json.dumps(vocab))
    (folder / "tok" / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = CLIPTokenizer(str(folder / "tok" / "vocab.json"), str(folder / "tok" / "merges.txt"),
                              model_max_length=16)
    text_encoder = CLIPTextModel(CLIPTextConfig(vocab_size=len(vocab), hidden_size=16, intermediate_size=32,
                                                num_hidden_layers=1, num_attention_heads=2,
                                                max_position_embeddings=16, bos_token_id=0, eos_token_id=1,
                                                pad_token_id=1))
    unet = UNet2DConditionModel(sample_size=4, in_channels=8, out_channels=4, block_out_channels=(16, 32),
                                layers_per_block=1, norm_num_groups=8, cross_attention_dim=16,
                                attention_head_dim=4, down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
                                up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"))
    vae = AutoencoderKL(block_out_channels=(8, 16), down_block_types=("DownEncoderBlock2D",) * 2,
                        up_block_types=("UpDecoderBlock2D",) * 2, latent_channels=4, norm_num_groups=8)
    pipeline = StableDiffusionInstructPix2PixPipeline(
        vae=vae, text_encoder=text_encoder, tokenizer=tokenizer, unet=unet,
        scheduler=DDPMScheduler(num_train_timesteps=100), safety_checker=None, feature_extractor=None,
        requires_safety_checker=False)
    pipeline.save_pretrained(folder / "pix2pix")
    return folder / "pix2pix"


def test_from_pretrained_fine_tunes_a_full_pix2pix_checkpoint(episodes, tmp_path, capsys):
    source = _tiny_pix2pix(tmp_path)
    out = tmp_path / "run"
    assert main(["imagine", "train", "--data", str(episodes), "--out", str(out), "--steps", "2",
                 "--from-pretrained", str(source), "--size", "16x16", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["step"] == 2 and result["train_pairs"] == 4
    model = load_imaginer(out)
    assert type(model).__name__ == "PretrainedImaginer"
    # The UNet moved, the frozen text encoder did not.
    from diffusers import UNet2DConditionModel

    original = UNet2DConditionModel.from_pretrained(source / "unet")
    assert any(not torch.equal(a, b) for a, b in zip(original.parameters(), model.unet.parameters()))
    goal = model.generate(np.zeros((1, 24, 32, 3), np.uint8), ["open"], [0], steps=2)
    assert goal.shape == (1, 16, 16, 3) and goal.dtype == np.uint8


def test_generate_writes_the_input_size_and_is_seeded(small_run, tmp_path):
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "first.png", np.random.default_rng(0).integers(0, 256, (30, 40, 3), dtype=np.uint8))
    outputs = []
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        assert main(["imagine", "generate", str(small_run), "--image", str(tmp_path / "first.png"),
                     "--instruction", "Open the cabinet top drawer", "--out", str(tmp_path / f"{name}.png"),
                     "--seed", str(seed), "--steps", "2"]) == 0
        outputs.append(iio.imread(tmp_path / f"{name}.png"))
    assert outputs[0].shape == (30, 40, 3)
    np.testing.assert_array_equal(outputs[0], outputs[1])
    assert not np.array_equal(outputs[0], outputs[2])


def test_bad_inputs_are_one_line_errors(small_run, tmp_path, capsys):
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "first.png", np.zeros((16, 24, 3), np.uint8))
    (tmp_path / "not_a_model").mkdir()
    cases = [
        ["imagine", "generate", str(tmp_path / "not_a_model"), "--image", str(tmp_path / "first.png"),
         "--instruction", "x", "--out", str(tmp_path / "g.png")],
        ["imagine", "generate", str(small_run), "--image", str(tmp_path / "missing.png"),
         "--instruction", "x", "--out", str(tmp_path / "g.png")],
        ["eval", str(tmp_path / "not_a_model"), "--tasks", "open_top_drawer", "--out", str(tmp_path / "e"),
         "--goal", "generated", "--goal-source", str(tmp_path / "not_a_model")],
    ]
    for argv in cases:
        assert main(argv) != 0
        error = capsys.readouterr().err.strip()
        assert len(error.splitlines()) == 1, error
    assert not (tmp_path / "g.png").exists()
    damaged = tmp_path / "damaged"
    import shutil

    shutil.copytree(small_run / "checkpoints" / "000004", damaged)
    (damaged / "unet" / "diffusion_pytorch_model.safetensors").write_bytes(b"garbage")
    assert main(["imagine", "generate", str(damaged), "--image", str(tmp_path / "first.png"),
                 "--instruction", "x", "--out", str(tmp_path / "g.png")]) != 0
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "damaged" in error, error


def test_train_goal_source_must_name_an_imagination_checkpoint():
    from foam.train import TrainConfig

    for bad in ("oracle", "generated:"):
        with pytest.raises(ValueError, match="goal_source=.* is invalid: give generated:CKPT"):
            TrainConfig(policy="foam", data="d", out="o", goal_source=bad)
    assert TrainConfig(policy="foam", data="d", out="o", goal_source="generated:x").goal_source == "generated:x"
