"""Behaviour of the policy network and wrapper, on tiny configs (32x40 images, k = 8)."""

import dataclasses
import json
import logging

import pytest
import torch
import torch.nn.functional as F

from foam.policy import vision
from foam.policy.config import POLICIES, PolicyConfig, PolicyFeatures
from foam.policy.policy import CheckpointMismatchError, FoamPolicy, NormalizationStats, policy_info

BATCH = 4
IMAGE_SIZE = (32, 40)
CHUNK = 8
ENCODER_DECODER_POLICIES = ("foam", "foam_no_fa", "gimg_act", "mt_act")


def tiny_config(policy: str, **changes) -> PolicyConfig:
    paper = PolicyConfig.preset(policy)
    chunk = CHUNK if paper.trunk == "encoder_decoder" else 4
    tiny = {
        "features": PolicyFeatures(image_size=IMAGE_SIZE, chunk_size=chunk),
        "backbone_width": 8,
        "backbone_norm": "group" if paper.backbone_norm == "group" else "batch",
        "backbone_weights": None,
        "goal_encoder": "shared",
        "token_dim": 32,
        "d_model": 32,
        "n_heads": 4,
        "ffn_dim": 64,
        "n_encoder_layers": 1 if paper.trunk == "encoder_decoder" else 0,
        "n_decoder_layers": 3,
        "latent_dim": 8,
        "n_posterior_layers": 1,
        "lr": 3e-3,
        "backbone_lr": 3e-3,
    }
    return dataclasses.replace(paper, **{**tiny, **changes})


def make_stats(config: PolicyConfig) -> NormalizationStats:
    f = config.features
    return NormalizationStats(
        qpos_mean=[0.1] * f.state_dim, qpos_std=[0.5] * f.state_dim,
        action_mean=[-0.2] * f.action_dim, action_std=[2.0] * f.action_dim,
    )


def make_batch(config: PolicyConfig, seed: int = 0) -> dict[str, torch.Tensor]:
    f = config.features
    g = torch.Generator().manual_seed(seed)
    k = f.chunk_size
    n_valid = torch.tensor([k, k - 2, 3, 1])[:BATCH].clamp(max=k)
    return {
        "images": torch.rand(BATCH, len(f.cameras), 3, *f.image_size, generator=g),
        "qpos": torch.randn(BATCH, f.state_dim, generator=g),
        "goal_image": torch.rand(BATCH, 3, *f.image_size, generator=g),
        "instruction_embedding": F.normalize(torch.randn(BATCH, 384, generator=g), dim=-1),
        "action": torch.randn(BATCH, k, f.action_dim, generator=g) * 2 - 0.2,
        "action_pad": torch.arange(k)[None] >= n_valid[:, None],
        "goal_index": n_valid - 1,
        "task_id": torch.arange(BATCH),
    }


def build(policy: str, seed: int = 0, **changes) -> tuple[FoamPolicy, dict[str, torch.Tensor]]:
    torch.manual_seed(seed)
    config = tiny_config(policy, **changes)
    return FoamPolicy(config, make_stats(config)), make_batch(config)


def eval_terms(policy: FoamPolicy, batch) -> dict[str, float]:
    """Loss terms with dropout off and the same latent noise every call."""
    policy.eval()
    torch.manual_seed(123)
    with torch.no_grad():
        _, terms = policy(batch)
    policy.train()
    return terms


def inference_batch(batch):
    return {k: v for k, v in batch.items() if k not in ("action", "action_pad", "goal_index")}


@pytest.mark.parametrize("name", POLICIES)
def test_training_on_a_fixed_batch_lowers_the_loss(name):
    policy, batch = build(name)
    optimizer = torch.optim.AdamW(policy.parameter_groups())
    before = eval_terms(policy, batch)
    for _ in range(20):
        loss, terms = policy(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    expected_terms = {"loss", policy.config.action_loss}
    expected_terms |= {"kl"} if policy.config.use_cvae else set()
    expected_terms |= {"foresight"} if policy.config.foresight else set()
    assert set(terms) == expected_terms and all(isinstance(v, float) for v in terms.values())
    after = eval_terms(policy, batch)
    assert after["loss"] < 0.7 * before["loss"]
    # Not just the KL collapsing: the actions themselves are fitted better.
    action_term = policy.config.action_loss
    assert after[action_term] < 0.9 * before[action_term]


@pytest.mark.parametrize("name", POLICIES)
def test_every_decoder_layer_is_on_the_path_to_the_loss(name):
    policy, batch = build(name)
    loss, _ = policy(batch)
    loss.backward()
    core = policy.core
    layers = core.gpt.blocks if core.config.trunk == "causal" else core.decoder.layers
    assert len(layers) == 3
    for index, layer in enumerate(layers):
        # Feed-forward weights of every layer: ACT's bug (only layer 0 used) leaves the later
        # layers with exactly zero gradient. (Layer 0's self-attention weights legitimately get
        # none: its queries start at zero, so its values are a constant, as in DETR/ACT.)
        ffn = layer.mlp if core.config.trunk == "causal" else layer.ffn
        for pname, param in ffn.named_parameters():
            assert param.grad is not None and param.grad.abs().sum() > 0, f"layer {index} {pname}"
        if core.config.trunk == "encoder_decoder":
            cross = layer.cross_attn.in_proj_weight.grad
            assert cross.abs().sum() > 0, f"layer {index} cross-attention"


def _changed(name, key, replacement) -> float:
    policy, batch = build(name)
    policy.eval()
    batch = inference_batch(batch)
    reference = policy.predict_chunk(batch)
    assert torch.equal(reference, policy.predict_chunk(batch))  # deterministic at eval
    other = dict(batch, **{key: replacement(batch[key])})
    return (policy.predict_chunk(other) - reference).abs().max().item()


def _other_instruction(x):
    return F.normalize(torch.randn(x.shape, generator=torch.Generator().manual_seed(9)), dim=-1)


def _other_goal(x):
    return x.flip(-1)


@pytest.mark.parametrize("name", ("foam", "mt_act", "baku"))
def test_instruction_changes_the_actions(name):
    assert _changed(name, "instruction_embedding", _other_instruction) > 1e-4


def test_gimg_act_ignores_the_instruction():
    assert _changed("gimg_act", "instruction_embedding", _other_instruction) == 0


@pytest.mark.parametrize("name", ("foam", "gimg_act"))
def test_goal_image_changes_the_actions(name):
    assert _changed(name, "goal_image", _other_goal) > 1e-4


def test_mt_act_ignores_the_goal_image():
    assert _changed("mt_act", "goal_image", _other_goal) == 0


def test_instruction_reaches_the_image_features_through_film():
    policy, batch = build("foam")
    with torch.no_grad():
        policy.core.film_generator.weight.normal_(0, 0.1)  # leave the zero (identity) init
    policy.eval()
    core = policy.core
    language = core.language_proj(batch["instruction_embedding"])
    other = core.language_proj(_other_instruction(batch["instruction_embedding"]))
    pixels = core.image_normalizer(batch["images"][:, 0])
    with torch.no_grad():
        a = core.obs_encoder(pixels, core._film_params(language))
        b = core.obs_encoder(pixels, core._film_params(other))
    assert (a - b).abs().max() > 1e-3


def test_gathered_foresight_head_matches_applying_it_to_every_query():
    policy, batch = build("foam")
    policy.eval()
    torch.manual_seed(5)
    _, terms = policy(batch)

    torch.manual_seed(5)  # the same latent sample as the loss above
    core = policy.core
    out = core(
        images=batch["images"],
        qpos=policy.normalize_qpos(batch["qpos"]),
        instruction=batch["instruction_embedding"],
        goal_image=batch["goal_image"],
        actions=policy.normalize_action(batch["action"]),
        action_pad=batch["action_pad"],
        goal_index=batch["goal_index"],
    )
    every_query = core.foresight_head(out.query_features)  # (B, k, tokens*d): the release's way
    selected = every_query[torch.arange(BATCH), batch["goal_index"]].view_as(out.foresight)
    assert torch.allclose(selected, out.foresight, atol=1e-6)
    ungathered_loss = F.huber_loss(selected, out.foresight_target, delta=1.0).item()
    assert abs(ungathered_loss - terms["foresight"]) < 1e-5


def test_posterior_computing_only_cls_in_its_last_layer_changes_nothing():
    policy, batch = build("foam")
    posterior = policy.core.posterior.eval()
    qpos = policy.normalize_qpos(batch["qpos"])
    actions = policy.normalize_action(batch["action"])
    mu, logvar = posterior(qpos, actions, batch["action_pad"])
    # The same tokens through every layer in full, CLS read at the end.
    prefix = [posterior.cls.expand(BATCH, -1, -1), posterior.qpos_proj(qpos)[:, None]]
    tokens = torch.cat([*prefix, posterior.action_proj(actions)], dim=1)
    padding = torch.cat([torch.zeros(BATCH, 2, dtype=torch.bool), batch["action_pad"]], dim=1)
    full = posterior.encoder(tokens, posterior.pos, padding)
    assert full.shape[1] == tokens.shape[1]
    expected_mu, expected_logvar = posterior.to_latent(full[:, 0]).chunk(2, dim=-1)
    assert torch.allclose(mu, expected_mu, atol=1e-6)
    assert torch.allclose(logvar, expected_logvar, atol=1e-6)


@pytest.mark.parametrize("name, goal_encoder", [
    ("foam", "shared"), ("foam", "trainable"), ("gimg_act", "shared"), ("foam_no_fa", "trainable"),
])
def test_goal_encoded_once_gives_the_same_actions_as_the_goal_image(name, goal_encoder):
    policy, batch = build(name, goal_encoder=goal_encoder)
    # A few training steps move the batch-norm statistics away from their initial values.
    optimizer = torch.optim.AdamW(policy.parameter_groups())
    for _ in range(2):
        loss, _ = policy(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
    inputs = inference_batch(batch)
    expected = policy.predict_chunk(inputs)
    goal_tokens = policy.encode_goal(inputs)
    assert goal_tokens.shape == (BATCH, policy.core.n_goal_tokens, policy.config.d_model)
    assert policy.training, "encoding a goal leaves the mode as it was"
    without_image = {k: v for k, v in inputs.items() if k != "goal_image"}
    found = policy.predict_chunk(without_image, goal_tokens=goal_tokens)
    assert torch.allclose(found, expected, atol=1e-5)
    other_goal = policy.encode_goal({**inputs, "goal_image": inputs["goal_image"].flip(0)})
    assert not torch.allclose(policy.predict_chunk(without_image, goal_tokens=other_goal), found)


def test_policies_without_goals_encode_none():
    policy, batch = build("mt_act")
    assert policy.encode_goal(inference_batch(batch)) is None


def test_stop_gradient_keeps_the_foresight_target_from_moving():
    grads = {}
    for stop_gradient in (True, False):
        # Same seed, same weights; only the foresight loss, so its target path is isolated.
        policy, batch = build(
            "foam", foresight_stop_gradient=stop_gradient, action_weight=0.0, kl_weight=0.0
        )
        policy.eval()
        torch.manual_seed(2)
        loss, _ = policy(batch)
        loss.backward()
        grads[stop_gradient] = policy.core.input_proj.weight.grad
    # The shared 1x1 conv makes both prediction inputs and the target; detaching the target
    # must change its gradient.
    assert not torch.allclose(grads[True], grads[False])


def test_checkpoint_round_trip_gives_identical_predictions(tmp_path):
    for name in ("foam", "baku"):
        policy, batch = build(name)
        policy.eval()
        expected = policy.predict_chunk(inference_batch(batch))
        folder = policy.save_pretrained(tmp_path / name)
        files = sorted(p.name for p in folder.iterdir())
        assert files == ["config.json", "model.safetensors", "stats.json"]
        loaded = FoamPolicy.from_pretrained(folder)
        assert loaded.config == policy.config and loaded.stats == policy.stats
        assert torch.equal(loaded.predict_chunk(inference_batch(batch)), expected)


def test_loading_mismatched_files_fails_clearly(tmp_path):
    policy, _ = build("foam")
    folder = policy.save_pretrained(tmp_path / "ckpt")
    config_text = (folder / "config.json").read_text()

    (folder / "config.json").write_text(tiny_config("foam_no_fa").to_json())
    mismatch = "does not match config.json.*unexpected: foresight_head"
    with pytest.raises(CheckpointMismatchError, match=mismatch):
        FoamPolicy.from_pretrained(folder)

    (folder / "config.json").write_text(tiny_config("foam", d_model=64, token_dim=64).to_json())
    with pytest.raises(CheckpointMismatchError, match="shape differs"):
        FoamPolicy.from_pretrained(folder)

    (folder / "config.json").write_text(config_text.replace('"n_heads": 4', '"n_heads": 5'))
    with pytest.raises(CheckpointMismatchError, match="n_heads=5"):
        FoamPolicy.from_pretrained(folder)

    (folder / "config.json").write_text(config_text)
    stats = json.loads((folder / "stats.json").read_text())
    stats["qpos"] = {"mean": [0.0] * 10, "std": [1.0] * 10}
    (folder / "stats.json").write_text(json.dumps(stats))
    with pytest.raises(CheckpointMismatchError, match="qpos 10 .*state_dim=14"):
        FoamPolicy.from_pretrained(folder)

    (folder / "stats.json").unlink()
    with pytest.raises(FileNotFoundError, match="missing stats.json"):
        FoamPolicy.from_pretrained(folder)


def test_normalisation_uses_the_given_stats_and_floors_tiny_std():
    config = tiny_config("foam")
    stats = dataclasses.replace(make_stats(config), action_std=(0.0,) * 14)
    policy = FoamPolicy(config, stats)
    action = torch.full((1, 14), 0.8)
    assert torch.allclose(policy.normalize_action(action), torch.full((1, 14), 100.0))
    assert torch.allclose(policy.unnormalize_action(policy.normalize_action(action)), action)


def test_batch_shapes_are_checked_against_the_config():
    policy, batch = build("foam")
    wrong_size = "batch\\['images'\\] has shape .* expects \\(4, 1, 3, 32, 40\\)"
    with pytest.raises(ValueError, match=wrong_size):
        policy.predict_chunk(dict(inference_batch(batch), images=batch["images"][..., :32]))
    with pytest.raises(KeyError, match="needs batch\\['goal_image'\\]"):
        policy.predict_chunk({k: v for k, v in inference_batch(batch).items() if k != "goal_image"})
    with pytest.raises(ValueError, match="goal_index"):
        policy(dict(batch, goal_index=torch.full((BATCH,), CHUNK)))


@pytest.mark.parametrize("name", ("foam", "baku"))
def test_bf16_autocast_trains_and_stays_close_to_fp32(name):
    policy, batch = build(name)
    policy.eval()  # no dropout, so both precisions see the same network
    torch.manual_seed(1)
    fp32_loss, _ = policy(batch)
    torch.manual_seed(1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bf16_loss, _ = policy(batch)
        chunk = policy.predict_chunk(inference_batch(batch))
    bf16_loss.backward()
    assert bf16_loss.dtype == torch.float32
    assert abs(bf16_loss.item() - fp32_loss.item()) < 0.05 * fp32_loss.item()
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)
    assert chunk.dtype == torch.float32
    assert torch.allclose(chunk, policy.predict_chunk(inference_batch(batch)), atol=0.1 * 2.0)


@pytest.mark.parametrize("name", POLICIES)
def test_weights_cast_once_give_the_actions_autocast_gives(name):
    policy, batch = build(name)
    policy.eval()
    inputs = inference_batch(batch)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        expected = policy.predict_chunk(inputs)
        policy.cast_matmul_weights(torch.bfloat16)
        found = policy.predict_chunk(inputs)
    linears = [m for m in policy.core.modules() if isinstance(m, torch.nn.Linear)]
    assert all(m.weight.dtype == torch.bfloat16 for m in linears)
    assert policy.normalize_qpos(batch["qpos"]).dtype == torch.float32
    assert torch.equal(found, expected)


def test_parameter_groups_split_the_backbone_from_the_rest():
    policy, _ = build("foam", goal_encoder="trainable", backbone_lr=1e-6)
    main, backbone = policy.parameter_groups()
    assert backbone["lr"] == 1e-6 and main["lr"] == policy.config.lr
    backbone_ids = {id(p) for p in backbone["params"]}
    assert {id(p) for p in policy.core.obs_encoder.parameters()} <= backbone_ids
    assert {id(p) for p in policy.core.goal_encoder.parameters()} <= backbone_ids
    assert not backbone_ids & {id(p) for p in main["params"]}
    assert len(backbone["params"]) + len(main["params"]) == len(list(policy.parameters()))


def test_frozen_goal_encoder_loads_weights_from_a_path_and_never_trains(tmp_path):
    from safetensors.torch import save_file
    from torchvision.models import resnet18

    reference = resnet18().state_dict()
    save_file(reference, tmp_path / "resnet18.safetensors")
    policy, batch = build(
        "foam", backbone_width=64, backbone_norm="frozen_batch", goal_encoder="frozen",
        backbone_weights=str(tmp_path / "resnet18.safetensors"),
    )
    core = policy.core
    assert torch.equal(core.goal_encoder.layer4[1].conv2.weight, reference["layer4.1.conv2.weight"])
    assert torch.equal(core.obs_encoder.conv1.weight, reference["conv1.weight"])
    policy.train()
    assert not core.goal_encoder.training
    assert all(not p.requires_grad for p in core.goal_encoder.parameters())
    loss, _ = policy(batch)
    loss.backward()
    assert all(p.grad is None for p in core.goal_encoder.parameters())
    # Encoding the goal once per rollout gives the actions the goal image gives.
    inputs = inference_batch(batch)
    goal_tokens = policy.encode_goal(inputs)
    assert not goal_tokens.requires_grad
    found = policy.predict_chunk(inputs, goal_tokens=goal_tokens)
    assert torch.allclose(found, policy.predict_chunk(inputs), atol=1e-5)


def test_missing_imagenet_weights_give_one_notice_not_a_crash(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    vision.imagenet_resnet18_state.cache_clear()
    vision.notice_once.cache_clear()
    with caplog.at_level(logging.WARNING, logger="foam.policy.vision"):
        for _ in range(2):
            build(
                "foam", backbone_width=64, backbone_norm="frozen_batch", goal_encoder="frozen",
                backbone_weights="imagenet",
            )
    notices = [r.getMessage() for r in caplog.records]
    assert len(notices) == 1, notices
    assert "ImageNet weights not found" in notices[0] and "\n" not in notices[0]
    vision.imagenet_resnet18_state.cache_clear()
    vision.notice_once.cache_clear()


PAPER_COUNTS = {  # (trainable in training, at inference), policy.md and the paper's Table I
    "foam": (165e6, 86e6),
    "foam_no_fa": (86e6, 86e6),
    "gimg_act": (84e6, 84e6),
    "mt_act": (86e6, 86e6),
    "baku": (11e6, 11e6),
}


@pytest.mark.parametrize("name", POLICIES)
def test_paper_preset_parameter_counts_match_the_paper(name):
    info = policy_info(name, "paper")
    assert set(info) == {"policy", "preset", "trainable_params", "inference_params"}
    training, inference = PAPER_COUNTS[name]
    assert abs(info["trainable_params"] / training - 1) < 0.05, info
    assert abs(info["inference_params"] / inference - 1) < 0.05, info
