"""train(): every policy learns, exact resume, the output folder, and the refusals."""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from foam.data.episode import write_episode
from foam.data.synthetic import synthetic_episode
from foam.machine import arithmetic_fingerprint
from foam.policy.config import POLICIES, PolicyConfig
from foam.policy.language import InstructionTable
from foam.policy.policy import FoamPolicy
from foam.train import (
    ResumeMismatchError,
    TrainConfig,
    plot_losses,
    read_log,
    step_in_backward,
    train,
    wants_step_in_backward,
)

torch.set_num_threads(1)

TASKS = ("pick_left_red_block", "open_top_drawer")
EPISODES_PER_TASK = 3
EPISODE_LENGTH = 12


def tiny_overrides(policy: str) -> dict:
    """A few-thousand-parameter version of each policy (paper preset otherwise, dropout kept)."""
    causal = PolicyConfig.preset(policy).trunk == "causal"
    return {
        "features": {"image_size": [32, 40], "chunk_size": 4 if causal else 8},
        "backbone_width": 8,
        "backbone_norm": "group" if causal else "batch",
        "backbone_weights": None,
        "goal_encoder": "shared",
        "token_dim": 32,
        "d_model": 32,
        "n_heads": 4,
        "ffn_dim": 64,
        "n_encoder_layers": 0 if causal else 1,
        "n_decoder_layers": 2,
        "latent_dim": 8,
        "n_posterior_layers": 1,
        "lr": 3e-3,
        "backbone_lr": 3e-3,
    }


def fake_table() -> InstructionTable:
    """Stands in for MiniLM embeddings: one fixed unit vector per instruction."""
    rng = np.random.default_rng(0)
    vectors = rng.normal(size=(len(TASKS), 384)).astype(np.float32)
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    return InstructionTable({task.replace("_", " "): v for task, v in zip(TASKS, vectors)})


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("episodes")
    rng = np.random.default_rng(0)
    for task in TASKS:
        for index in range(EPISODES_PER_TASK):
            episode = synthetic_episode(
                rng, length=EPISODE_LENGTH, image_size=(48, 64), task=task,
                instruction=task.replace("_", " "), seed=index,
            )
            write_episode(folder / f"{task}_ep{index:05d}.hdf5", episode)
    return folder


def run(data_dir: Path, out: Path, policy: str = "foam", **changes):
    options = dict(
        policy=policy, data=data_dir, out=out, steps=8, batch_size=4, log_every=2,
        save_every=4, eval_every=4, val_fraction=0.34, num_workers=0,
        policy_overrides=tiny_overrides(policy),
    )
    return train(TrainConfig(**{**options, **changes}), instruction_table=fake_table())


def weights(out: Path) -> dict[str, torch.Tensor]:
    return load_file(out / "checkpoints" / "last" / "model.safetensors")


@pytest.fixture(scope="module")
def foam_run(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("foam_run") / "run"
    return out, run(data_dir, out)


@pytest.mark.parametrize("policy", POLICIES)
def test_every_policy_trains_and_its_loss_falls(data_dir, tmp_path, policy):
    # BAKU's deterministic head sits at the mean action (MSE ~1) for its first ~60 steps here;
    # the CVAE policies start with a large KL that falls at once.
    steps = 120 if policy == "baku" else 40
    result = run(data_dir, tmp_path / policy, policy, steps=steps, log_every=steps // 8,
                 eval_every=0, save_every=steps)
    losses = [record["loss"] for record in read_log(tmp_path / policy / "train_log.jsonl")]
    assert len(losses) == 8
    assert min(losses[-2:]) < 0.8 * losses[0]
    assert result.step == steps and result.start_step == 0
    assert set(result.train) >= {"loss", PolicyConfig.preset(policy).action_loss}
    assert set(result.val) >= {"val_loss"}
    json.dumps(result.to_dict())


def test_n_steps_straight_equal_half_then_resume_to_the_last_bit(data_dir, tmp_path):
    # FoAM keeps the paper's dropout and samples the CVAE latent: both must be restored.
    straight = tmp_path / "straight"
    run(data_dir, straight, eval_every=0)
    split = tmp_path / "split"
    # Other workers (read-ahead must not skip samples) and evaluations (must not move the RNG).
    run(data_dir, split, steps=4, num_workers=1, eval_every=2)
    resumed = run(data_dir, split, steps=8, resume=True, num_workers=1, eval_every=2)
    assert resumed.start_step == 4 and resumed.step == 8
    expected, found = weights(straight), weights(split)
    assert expected.keys() == found.keys()
    assert all(torch.equal(expected[key], found[key]) for key in expected)
    train_losses = [(r["step"], r["loss"]) for r in read_log(straight / "train_log.jsonl")]
    split_losses = [(r["step"], r["loss"]) for r in read_log(split / "train_log.jsonl")]
    assert split_losses == train_losses


def test_step_in_backward_gives_the_same_weights_and_resumes_exactly(data_dir, tmp_path):
    plain = tmp_path / "plain"
    run(data_dir, plain, eval_every=0, step_in_backward=False)
    fused = tmp_path / "fused"
    run(data_dir, fused, steps=4, eval_every=0, step_in_backward=False)  # either may resume
    result = run(data_dir, fused, steps=8, resume=True, eval_every=0, step_in_backward=True)
    assert result.step_in_backward
    expected, found = weights(plain), weights(fused)
    assert all(torch.equal(expected[key], found[key]) for key in expected)


def test_step_in_backward_updates_each_parameter_during_backward():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.ReLU(), torch.nn.Linear(8, 3))
    twin = copy.deepcopy(model)
    x = torch.randn(5, 4)
    plain = torch.optim.AdamW(model.parameters(), lr=0.1, fused=True)
    model(x).square().sum().backward()
    plain.step()
    fused = torch.optim.AdamW(twin.parameters(), lr=0.1, fused=True)
    handles = step_in_backward(fused)
    twin(x).square().sum().backward()
    assert all(p.grad is None for p in twin.parameters())
    assert all(torch.equal(a, b) for a, b in zip(model.parameters(), twin.parameters()))
    for handle in handles:
        handle.remove()


def test_step_in_backward_is_chosen_for_large_gradients_where_allowed():
    config = TrainConfig(policy="foam", data="d", out="o")
    small = torch.nn.Linear(8, 8)
    large = torch.nn.Linear(8192, 8192, device="meta")  # 256 MiB of float32 gradients
    assert not wants_step_in_backward(config, small, processes=1)
    assert wants_step_in_backward(config, large, processes=1)
    assert not wants_step_in_backward(config, large, processes=2)
    clipped = dataclasses.replace(config, grad_clip_norm=1.0)
    assert not wants_step_in_backward(clipped, large, processes=1)
    forced = dataclasses.replace(config, step_in_backward=True)
    assert wants_step_in_backward(forced, small, processes=1)
    with pytest.raises(ValueError, match="step_in_backward=True cannot run on 2 processes"):
        wants_step_in_backward(forced, small, processes=2)


def test_every_seed_and_split_trains_from_one_frame_cache(data_dir, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(data_dir, data, ignore=shutil.ignore_patterns(".foam_cache"))
    splits = []
    for seed, split_seed in ((0, None), (1, None), (1, 0)):
        out = tmp_path / f"seed{seed}_split{split_seed}"
        run(data, out, steps=2, save_every=2, eval_every=2, seed=seed, split_seed=split_seed)
        splits.append(json.loads((out / "checkpoints" / "last" / "training_state" / "state.json").read_text())["split"])
    assert splits[0] != splits[1]  # another seed, another split: it used to resize every frame again
    assert splits[2] == splits[0]  # split_seed 0: seed 1's run trains on seed 0's episodes
    assert len(list((data / ".foam_cache").glob("frames-*.npy"))) == 1


def test_train_log_has_the_documented_fields(foam_run):
    out, _ = foam_run
    records = read_log(out / "train_log.jsonl")
    assert [r["step"] for r in records] == [2, 4, 6, 8]
    for record in records:
        assert {"step", "loss", "l1", "kl", "foresight", "samples_per_s",
                "data_time_fraction", "lr", "backbone_lr"} <= set(record)
        assert record["samples_per_s"] > 0 and 0 <= record["data_time_fraction"] < 1
    assert {"val_loss", "val_l1", "val_kl", "val_foresight"} <= set(records[1])
    assert "val_loss" not in records[0]


def test_output_folder_layout(foam_run):
    out, result = foam_run
    checkpoints = out / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000004", "000008", "last"]
    assert (checkpoints / "last").resolve() == (checkpoints / "000008").resolve()
    assert Path(result.checkpoint) == checkpoints / "000008"
    step = checkpoints / "000008"
    for name in ("config.json", "model.safetensors", "stats.json", "instructions.safetensors",
                 "train_config.json", "dataset.json"):
        assert (step / name).is_file(), name
    state = step / "training_state"
    for name in ("state.json", "optimizer.safetensors", "optimizer.json", "scheduler.json",
                 "rng_state_0.json"):
        assert (state / name).is_file(), name
    assert json.loads((state / "state.json").read_text())["step"] == 8
    assert (out / "loss.png").stat().st_size > 0
    assert any((out / "tb").iterdir())
    # Recorded at 48x64, trained at 32x40: evaluation renders at the recorded size by default.
    from foam.evaluate import recorded_image_size

    assert json.loads((step / "dataset.json").read_text())["image_size"] == [48, 64]
    assert recorded_image_size(step) == (48, 64)
    assert not list(checkpoints.glob(".*")), "temporary folders left behind"


def test_checkpoint_round_trips_through_from_pretrained(foam_run, data_dir):
    out, _ = foam_run
    policy = FoamPolicy.from_pretrained(out / "checkpoints" / "last")
    stored = weights(out)
    assert all(torch.equal(value, stored[key]) for key, value in policy.core.state_dict().items())
    saved = json.loads((out / "checkpoints" / "last" / "train_config.json").read_text())
    config = TrainConfig.from_dict(saved)
    assert config.policy == "foam" and config.steps == 8
    table = InstructionTable.load(out / "checkpoints" / "last" / "instructions.safetensors")
    assert table.instructions == sorted(task.replace("_", " ") for task in TASKS)
    features = policy.config.features
    batch = {
        "images": torch.rand(2, 1, 3, *features.image_size),
        "qpos": torch.zeros(2, 14),
        "goal_image": torch.rand(2, 3, *features.image_size),
        "instruction_embedding": torch.from_numpy(table.stack(table.instructions)),
    }
    chunk = policy.predict_chunk(batch)
    assert chunk.shape == (2, features.chunk_size, 14) and torch.isfinite(chunk).all()
    assert torch.equal(chunk, policy.predict_chunk(batch))


def test_refuses_to_overwrite_a_run_without_resume(foam_run, data_dir, tmp_path):
    out, _ = foam_run
    with pytest.raises(FileExistsError, match="--resume"):
        run(data_dir, out)
    with pytest.raises(FileNotFoundError, match="drop --resume"):
        run(data_dir, tmp_path / "empty", resume=True)


@pytest.mark.parametrize(
    ("changes", "named"),
    [
        ({"policy": "mt_act", "policy_overrides": tiny_overrides("mt_act")}, "policy='foam'"),
        ({"batch_size": 2}, "batch_size=4"),
        ({"split_seed": 3}, "split_seed=None"),
        ({"policy_overrides": {**tiny_overrides("foam"), "d_model": 64, "token_dim": 64}},
         "policy_overrides"),
    ],
)
def test_resuming_with_other_settings_fails_clearly(foam_run, data_dir, changes, named):
    out, _ = foam_run
    with pytest.raises(ResumeMismatchError, match=named):
        run(data_dir, out, steps=10, resume=True, **changes)


def test_a_checkpoint_older_than_a_config_field_resumes_with_its_default(data_dir, tmp_path):
    out = tmp_path / "run"
    run(data_dir, out, steps=2, save_every=2, eval_every=2)
    config_file = out / "checkpoints" / "last" / "config.json"
    saved = json.loads(config_file.read_text())
    # As a checkpoint written before these fields existed (their defaults are "off").
    del saved["query_every"], saved["instruction_dropout"]
    config_file.write_text(json.dumps(saved))
    assert run(data_dir, out, steps=3, save_every=2, eval_every=2, resume=True).start_step == 2
    with pytest.raises(ResumeMismatchError, match="query_every"):
        run(data_dir, out, steps=4, resume=True,
            policy_overrides={**tiny_overrides("foam"), "query_every": 2})


def test_a_resume_on_another_kind_of_machine_warns_and_goes_on(data_dir, tmp_path, caplog):
    out = tmp_path / "run"
    run(data_dir, out, steps=2, save_every=1, eval_every=0)
    state_file = out / "checkpoints" / "last" / "training_state" / "state.json"
    state = json.loads(state_file.read_text())
    assert state["machine"] == arithmetic_fingerprint(torch.device("cpu"))
    with caplog.at_level("WARNING", logger="foam.train"):
        run(data_dir, out, steps=3, save_every=1, eval_every=0, resume=True)
    assert "another kind of machine" not in caplog.text  # same machine: silent

    state = json.loads(state_file.read_text())
    machine = state["machine"]
    state["machine"] = {**machine, "cpu": "Other CPU (family 25, model 17)", "threads": "64"}
    state_file.write_text(json.dumps(state))
    with caplog.at_level("WARNING", logger="foam.train"):
        result = run(data_dir, out, steps=4, save_every=1, eval_every=0, resume=True)
    assert result.start_step == 3 and result.step == 4
    assert f"cpu: Other CPU (family 25, model 17) -> {machine['cpu']}" in caplog.text
    assert f"threads: 64 -> {machine['threads']}" in caplog.text
    assert "torch:" not in caplog.text  # only what differs is named

    caplog.clear()
    state = json.loads(state_file.read_text())
    del state["machine"]  # a checkpoint older than the fingerprint: nothing to compare with
    state_file.write_text(json.dumps(state))
    with caplog.at_level("WARNING", logger="foam.train"):
        run(data_dir, out, steps=5, save_every=1, eval_every=0, resume=True)
    assert "another kind of machine" not in caplog.text


def test_resume_at_the_last_step_trains_nothing(foam_run, data_dir):
    out, _ = foam_run
    before = weights(out)
    result = run(data_dir, out, resume=True)
    assert result.start_step == result.step == 8
    assert "nothing to train" in result.summary()
    assert all(torch.equal(value, weights(out)[key]) for key, value in before.items())


def test_last_is_a_file_where_links_fail(data_dir, tmp_path, monkeypatch):
    def refuse(self, target, target_is_directory=False):
        raise OSError("links not supported")

    monkeypatch.setattr(Path, "symlink_to", refuse)
    out = tmp_path / "run"
    run(data_dir, out, steps=2, save_every=2)
    last = out / "checkpoints" / "last"
    assert last.is_file() and not last.is_symlink() and last.read_text().strip() == "000002"
    result = run(data_dir, out, steps=3, save_every=2, resume=True)
    assert result.start_step == 2 and last.read_text().strip() == "000003"


def test_bf16_and_gradient_accumulation(data_dir, tmp_path):
    result = run(data_dir, tmp_path / "bf16", steps=3, mixed_precision="bf16",
                 gradient_accumulation_steps=2)
    assert all(np.isfinite(v) for v in result.train.values())
    state = json.loads((Path(result.checkpoint) / "training_state" / "state.json").read_text())
    dataset_size = 4 * EPISODE_LENGTH  # two train episodes per task
    assert state["sampler"]["epoch"] * dataset_size + state["sampler"]["position"] == 3 * 2 * 4
    # The accelerate state was released: a later fp32 run in this process still works.
    run(data_dir, tmp_path / "fp32", steps=1)


def test_plot_covers_every_loss_term(foam_run, tmp_path):
    out, _ = foam_run
    png = plot_losses(out / "train_log.jsonl", tmp_path / "loss.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("changes", "named"),
    [
        ({"policy": "act"}, "policy"),
        ({"steps": 0}, "steps"),
        ({"mixed_precision": "fp16"}, "mixed_precision"),
        ({"val_fraction": 1.0}, "val_fraction"),
        ({"lr": 0.0}, "lr"),
        ({"split_seed": 1.5}, "split_seed"),
        ({"policy_overrides": {"widht": 3}}, "widht"),
        ({"policy_overrides": {"features": {"size": 3}}}, "features"),
        ({"step_in_backward": True, "gradient_accumulation_steps": 2}, "step_in_backward"),
        ({"step_in_backward": True, "grad_clip_norm": 1.0}, "step_in_backward"),
    ],
)
def test_config_rejects_bad_values_by_name(changes, named):
    with pytest.raises(ValueError, match=named):
        TrainConfig(**{"policy": "foam", "data": "d", "out": "o", **changes})


def test_config_json_round_trip():
    config = TrainConfig(policy="baku", data=Path("d"), out=Path("o"), preset="cpu",
                         policy_overrides={"features": {"image_size": (64, 80)}})
    back = TrainConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert back == config and back.data == "d"
    with pytest.raises(ValueError, match="unknown TrainConfig fields"):
        TrainConfig.from_dict({**config.to_dict(), "epochs": 3})


DDP_SCRIPT = """
import sys
sys.path.insert(0, {tests!r})
from test_train import fake_table, tiny_overrides
from foam.train import TrainConfig, train

out, steps, resume = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "resume"
config = TrainConfig(policy="foam", data={data!r}, out=out, steps=steps, batch_size=2, log_every=1,
                     save_every=2, eval_every=0, num_workers=0, cpu=True, resume=resume,
                     policy_overrides=tiny_overrides("foam"))
result = train(config, instruction_table=fake_table())
print("world", result.process_index, flush=True)
"""


@pytest.mark.timeout(300)
def test_two_process_cpu_ddp_trains_and_resumes_exactly(data_dir, tmp_path):
    """torchrun with two CPU processes (gloo DDP through accelerate): both ranks save their RNG,
    and 4 steps straight equal 2 + resume + 2 to the last bit."""
    import os
    import subprocess
    import sys

    script = tmp_path / "ddp_train.py"
    script.write_text(DDP_SCRIPT.format(tests=str(Path(__file__).parent), data=str(data_dir)))
    env = dict(os.environ, OMP_NUM_THREADS="1")

    def launch(out: Path, steps: int, mode: str = "fresh") -> None:
        command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
                   "--nproc_per_node", "2", str(script), str(out), str(steps), mode]
        run = subprocess.run(command, env=env, capture_output=True, text=True, timeout=240)
        assert run.returncode == 0, run.stderr[-3000:]
        assert sorted(line for line in run.stdout.splitlines() if line.startswith("world")) == [
            "world 0", "world 1"]

    launch(tmp_path / "straight", 4)
    launch(tmp_path / "resumed", 2)
    state = tmp_path / "resumed" / "checkpoints" / "000002" / "training_state"
    assert json.loads((state / "state.json").read_text())["world_size"] == 2
    assert (state / "rng_state_1.json").is_file()
    launch(tmp_path / "resumed", 4, "resume")
    straight = load_file(tmp_path / "straight" / "checkpoints" / "000004" / "model.safetensors")
    resumed = load_file(tmp_path / "resumed" / "checkpoints" / "000004" / "model.safetensors")
    assert straight.keys() == resumed.keys()
    assert all(torch.equal(straight[key], resumed[key]) for key in straight)


def test_a_copied_run_whose_last_link_became_a_folder_still_moves_last(tmp_path):
    """`cp -r` and shutil.copytree follow checkpoints/last: the next save must still point it."""
    from foam.train_io import last_checkpoint, point_last

    checkpoints = tmp_path / "run" / "checkpoints"
    for name in ("000004", "last", "000008"):  # "last": the copy of 000004 the link became
        (checkpoints / name).mkdir(parents=True)
        (checkpoints / name / "model.safetensors").write_text(name)
    point_last(checkpoints, "000008")
    assert (checkpoints / "last").is_symlink() and last_checkpoint(tmp_path / "run").name == "000008"
    assert (checkpoints / "000004" / "model.safetensors").read_text() == "000004"
