import dataclasses

import pytest

from foam.policy.config import POLICIES, PRESETS, PolicyConfig, PolicyFeatures


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("policy", POLICIES)
def test_every_preset_builds_and_survives_a_json_round_trip(policy, preset):
    config = PolicyConfig.preset(policy, preset)
    assert config.policy == policy
    restored = PolicyConfig.from_json(config.to_json())
    assert restored == config
    assert isinstance(restored.features.image_size, tuple)
    assert isinstance(restored.film_stages, tuple)


def test_presets_differ_as_the_paper_table_says():
    foam, no_fa, gimg, mt, baku = (PolicyConfig.preset(p) for p in POLICIES)
    assert foam.foresight and not no_fa.foresight
    assert dataclasses.replace(no_fa, foresight=True, policy="foam") == foam
    assert gimg.goal_image and not gimg.uses_language
    assert mt.uses_language and not mt.goal_image and not mt.posterior_uses_qpos
    assert baku.trunk == "causal" and baku.features.chunk_size == 10 and not baku.use_cvae
    assert (foam.action_weight, foam.foresight_weight, foam.kl_weight) == (1.0, 2.0, 10.0)
    trunk = (foam.n_encoder_layers, foam.n_decoder_layers, foam.d_model, foam.ffn_dim)
    assert trunk == (4, 7, 512, 3200)


def test_unknown_names_fail_listing_the_known_ones():
    with pytest.raises(ValueError, match="foam_no_fa.*baku"):
        PolicyConfig.preset("act")
    with pytest.raises(ValueError, match="paper, cpu"):
        PolicyConfig.preset("foam", "gpu")
    with pytest.raises(ValueError, match="unknown PolicyConfig fields \\['hidden'\\]"):
        PolicyConfig.from_dict({**PolicyConfig().to_dict(), "hidden": 3})


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"n_heads": 7}, "n_heads=7 .*divide d_model=512"),
        ({"backbone_weights": None}, "goal_encoder='frozen'.*meaningless"),
        ({"goal_encoder": "cached"}, "goal_encoder='cached'.*frozen, shared, trainable"),
        ({"film_stages": (5,)}, "film_stages=\\(5,\\).*1..4"),
        ({"backbone_width": 32}, "backbone_weights=.imagenet.*backbone_width=64"),
        ({"goal_image": False}, "foresight=True.*goal_image=True"),
        ({"token_dim": 256}, "token_dim=256.*d_model=512"),
        ({"trunk": "causal"}, "n_encoder_layers=4.*decoder-only"),
        ({"dropout": 1.0}, "dropout=1.0"),
        ({"kl_weight": -1.0}, "kl_weight=-1.0"),
        ({"policy": "act"}, "policy='act'.*known policies"),
    ],
)
def test_invalid_values_are_rejected_naming_value_and_allowed(changes, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(PolicyConfig(), **changes)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"cameras": ("head", "head")}, "cameras"),
        ({"cameras": ()}, "cameras"),
        ({"image_size": (16, 640)}, "image_size"),
        ({"chunk_size": 0}, "chunk_size=0"),
    ],
)
def test_invalid_features_are_rejected(changes, message):
    with pytest.raises(ValueError, match=message):
        PolicyFeatures(**changes)
