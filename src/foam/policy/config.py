"""PolicyConfig: one frozen dataclass describing FoAM and its four baselines.

The five policies are presets of this one config (see ``PolicyConfig.preset``) built by one
core module; no model reads anything but its config. Field defaults are FoAM's paper values
(policy.md section 2), so a preset only states how it differs.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from collections.abc import Mapping
from typing import Any

POLICIES = ("foam", "foam_no_fa", "gimg_act", "mt_act", "baku")
PRESETS = ("paper", "cpu", "cpu_precise", "cpu_goal")
LANGUAGE_EMBEDDING_DIM = 384  # all-MiniLM-L6-v2

_CHOICES = {
    "backbone_norm": ("batch", "frozen_batch", "group"),
    "film_placement": ("after_bn2", "after_block"),
    "image_tokens": ("feature_map", "spatial_softmax"),
    "language_projection": ("linear", "mlp"),
    "goal_encoder": ("frozen", "shared", "trainable"),
    "trunk": ("encoder_decoder", "causal"),
    "action_loss": ("l1", "mse"),
}


def _fail(name: str, value: Any, allowed: str) -> None:
    raise ValueError(f"{name}={value!r} is invalid: {allowed}")


def from_mapping(cls, data: Mapping[str, Any]):
    """``cls(**data)`` for a dataclass, refusing unknown fields by name."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {unknown}; known fields: {sorted(known)}")
    return cls(**data)


@dataclass(frozen=True)
class PolicyFeatures:
    """Shapes shared by dataset, policy and evaluator (read from episode metadata).

    Attributes:
        cameras: camera names, in the order of the batch's ``images`` camera axis.
        image_size: (H, W) of every camera image and of the goal image.
        state_dim: length of ``qpos``.
        action_dim: length of one action.
        chunk_size: k, actions predicted per query (FoAM: about the longest episode).
        crop: None, or the region ``(top, left, height, width)``, as fractions of the frame, cut
            from every head frame and from the goal image before resizing to ``image_size``
            (wrist frames stay whole). The same fractions apply at any render size.
        goal_difference: feed a goal-conditioned policy its goal as the difference from the
            episode's first head frame, ``(goal - first) / 2 + 1/2`` per pixel: what the task
            changes stands out and everything it leaves alone is flat gray, so the goal names its
            target by where the scene changed rather than by how it looks. Needs the head
            camera (the first frame comes from it); policies without a goal ignore it.
    """

    cameras: tuple[str, ...] = ("head",)
    image_size: tuple[int, int] = (480, 640)
    state_dim: int = 14
    action_dim: int = 14
    chunk_size: int = 450
    crop: tuple[float, float, float, float] | None = None
    goal_difference: bool = False

    def __post_init__(self):
        # JSON gives lists; the dataclass is frozen, so normalise through object.__setattr__.
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "image_size", tuple(self.image_size))
        if self.crop is not None:
            object.__setattr__(self, "crop", tuple(float(v) for v in self.crop))
            if len(self.crop) != 4:
                _fail("crop", self.crop, "need 4 fractions (top, left, height, width)")
            top, left, height, width = self.crop
            inside = (0 <= top < 1 and 0 <= left < 1 and height > 0 and width > 0
                      and top + height <= 1 + 1e-9 and left + width <= 1 + 1e-9)
            if not inside:
                _fail("crop", self.crop, "need a box inside the frame: 0 <= top, left; "
                      "height, width > 0; top + height <= 1; left + width <= 1")
        named = all(isinstance(c, str) and c for c in self.cameras)
        if not self.cameras or len(set(self.cameras)) != len(self.cameras) or not named:
            _fail("cameras", self.cameras, "need one or more distinct non-empty names")
        if not isinstance(self.goal_difference, bool):
            _fail("goal_difference", self.goal_difference, "need true or false")
        if self.goal_difference and "head" not in self.cameras:
            _fail("goal_difference", self.goal_difference,
                  "the goal's reference is the first head frame: add 'head' to cameras")
        sizes_ok = all(isinstance(s, int) and s >= 32 for s in self.image_size)
        if len(self.image_size) != 2 or not sizes_ok:
            _fail("image_size", self.image_size, "need (H, W), integers >= 32")
        for name in ("state_dim", "action_dim", "chunk_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                _fail(name, value, "need a positive integer")


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that defines a policy network, its loss and its optimiser groups.

    Attributes:
        policy: which of the five policies this is: "foam", "foam_no_fa", "gimg_act",
            "mt_act", "baku". A label carried into checkpoints and reports.
        features: input/output shapes and chunk size k.

        backbone_width: channels of the ResNet-18 stem and first stage (64 = torchvision's).
        backbone_stages: ResNet stages kept (4 = output stride 32, 300 tokens at 480x640).
        backbone_norm: "frozen_batch" (ACT/FoAM under ImageNet weights), "batch" (training
            from scratch), "group" (BAKU).
        backbone_weights: None for random initialisation, "imagenet" for torchvision's cached
            ResNet-18 weights, or a path to a ResNet-18 state dict. Used when a model is built
            fresh (never by ``from_pretrained``); missing ImageNet weights give one notice.
        film_stages: ResNet stages (1-4) whose blocks are FiLM-conditioned on the projected
            instruction; () disables FiLM.
        film_placement: "after_bn2" (y <- (1+gamma)*y + beta before the residual sum, FoAM and
            MT-ACT) or "after_block" (after the block's output, BAKU).
        image_tokens: "feature_map" (shared 1x1 conv, one token per feature-map cell) or
            "spatial_softmax" (BAKU: one token per camera).

        language_token: add the projected instruction as a token.
        language_projection: "linear" (384 -> token_dim) or "mlp" (BAKU: 384 -> 512 -> 512).

        goal_image: condition on a goal image (its feature map becomes tokens).
        goal_encoder: "frozen" (ResNet-18 with ImageNet weights, no gradient; the paper),
            "shared" (the observation encoder, FiLM included), or "trainable" (a separate
            plain ResNet-18). A frozen random network is rejected as meaningless.

        token_dim: width of the projected instruction, state and image tokens; the FiLM
            source. Equals d_model for the encoder-decoder trunk.
        trunk: "encoder_decoder" (ACT: encoder over tokens, decoder with k queries) or
            "causal" (BAKU: GPT over [prompt, cameras, state, action token]).
        d_model: trunk width.
        n_heads: attention heads.
        ffn_dim: feed-forward width.
        dropout: dropout in the trunk.
        n_encoder_layers: encoder layers (0 for the decoder-only causal trunk).
        n_decoder_layers: decoder layers, or GPT blocks for the causal trunk.

        use_cvae: train as a CVAE with a posterior over actions; z = 0 at inference.
        latent_dim: size of z.
        n_posterior_layers: transformer layers of the CVAE posterior.
        posterior_uses_qpos: the posterior sees [CLS, qpos, actions] (ACT, FoAM) rather than
            [CLS, actions] (MT-ACT).

        foresight: the foresight-augmentation (FA) head: the decoder output at the
            goal-aligned query predicts the goal's token map (after the shared 1x1 conv).
        foresight_stop_gradient: detach that target (the release let it move).
        foresight_weight: beta, weight of the Huber(delta=1) foresight loss.

        action_loss: "l1" (ACT family) or "mse" (BAKU's deterministic head: its fixed-std
            Gaussian likelihood is MSE up to scale); averaged over non-padded steps.
        action_weight: alpha, weight of the action loss.
        kl_weight: gamma, weight of the KL term.

        image_shift: random-shift augmentation in training (DrQ): every sample's frames and
            its goal image are padded by this many pixels (edge-replicated) and cut back at one
            random offset, the same for all of that sample's images so goal and observation
            stay aligned; 0 = off. Never applied at evaluation or validation.
        start_tolerance: training targets of the steps before the robot first moves (every
            action within this many radians of the episode's first) are the chunk that starts
            where it moves, so the policy learns to set off from rest instead of predicting
            the median rest-then-move chunk, which re-queried every step keeps it at rest.
            0 = the recorded chunks as they are.
        instruction_norm: centre the instruction embedding on the training instructions' mean
            and divide by their RMS spread (stats.json keeps both). MiniLM puts "left" and
            "right" 0.96 apart in cosine, and 91% of an embedding's length is shared by all
            tasks: centring and scaling make the differences the projection sees large.
        instruction_dropout: in training, the probability that a sample's instruction
            embedding (as the network sees it, after instruction_norm) is zeroed, so that the
            goal image alone must say what to do; a goal-conditioned policy then has a path
            that does not depend on knowing the instruction's words (unseen tasks). 0 = off.

        query_every: the query period evaluation uses unless told otherwise: each chunk runs
            this many steps (blended by temporal aggregation) before the next query. A policy
            that learned a slow start from rest can stay at rest when re-queried every step
            (docs/cpu_recipe.md), so the period belongs to the trained policy, like LeRobot's
            ``n_action_steps``; 1 to chunk_size.

        lr: AdamW learning rate of everything but the image backbone.
        backbone_lr: AdamW learning rate of the image backbone(s).
        weight_decay: AdamW weight decay.
    """

    policy: str = "foam"
    features: PolicyFeatures = field(default_factory=PolicyFeatures)

    backbone_width: int = 64
    backbone_stages: int = 4
    backbone_norm: str = "frozen_batch"
    backbone_weights: str | None = "imagenet"
    film_stages: tuple[int, ...] = (2, 3, 4)
    film_placement: str = "after_bn2"
    image_tokens: str = "feature_map"

    language_token: bool = True
    language_projection: str = "linear"

    goal_image: bool = True
    goal_encoder: str = "frozen"

    token_dim: int = 512
    trunk: str = "encoder_decoder"
    d_model: int = 512
    n_heads: int = 8
    ffn_dim: int = 3200
    dropout: float = 0.1
    n_encoder_layers: int = 4
    n_decoder_layers: int = 7

    use_cvae: bool = True
    latent_dim: int = 32
    n_posterior_layers: int = 4
    posterior_uses_qpos: bool = True

    foresight: bool = True
    foresight_stop_gradient: bool = True
    foresight_weight: float = 2.0

    action_loss: str = "l1"
    action_weight: float = 1.0
    kl_weight: float = 10.0

    image_shift: int = 0
    start_tolerance: float = 0.0
    instruction_norm: bool = False
    instruction_dropout: float = 0.0
    query_every: int = 1

    lr: float = 1e-5
    backbone_lr: float = 1e-5
    weight_decay: float = 1e-4

    def __post_init__(self):
        if isinstance(self.features, dict):
            object.__setattr__(self, "features", from_mapping(PolicyFeatures, self.features))
        object.__setattr__(self, "film_stages", tuple(self.film_stages))
        if self.policy not in POLICIES:
            _fail("policy", self.policy, f"known policies: {', '.join(POLICIES)}")
        for name, allowed in _CHOICES.items():
            if getattr(self, name) not in allowed:
                _fail(name, getattr(self, name), f"allowed: {', '.join(allowed)}")
        self._check_sizes()
        self._check_vision()
        self._check_trunk()

    def _reject(self, name: str, allowed: str) -> None:
        _fail(name, getattr(self, name), allowed)

    def _check_sizes(self):
        positive = (
            "backbone_width", "token_dim", "d_model", "n_heads", "ffn_dim", "n_decoder_layers",
            "latent_dim",
        )
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                self._reject(name, "need a positive integer")
        if self.d_model % self.n_heads:
            self._reject("n_heads", f"must divide d_model={self.d_model}")
        if not self.start_tolerance >= 0:
            self._reject("start_tolerance", "need radians >= 0")
        if not isinstance(self.image_shift, int) or self.image_shift < 0:
            self._reject("image_shift", "need an integer number of pixels >= 0")
        if not isinstance(self.query_every, int) or not 1 <= self.query_every <= self.features.chunk_size:
            self._reject("query_every", f"need an integer in [1, chunk_size={self.features.chunk_size}]")
        if not 0.0 <= self.instruction_dropout < 1.0:
            self._reject("instruction_dropout", "need a probability 0 <= p < 1")
        if not 0.0 <= self.dropout < 1.0:
            self._reject("dropout", "need 0 <= dropout < 1")
        non_negative = (
            "action_weight", "kl_weight", "foresight_weight", "lr", "backbone_lr", "weight_decay"
        )
        for name in non_negative:
            if getattr(self, name) < 0:
                self._reject(name, "must be >= 0")
        if self.use_cvae and self.n_posterior_layers < 1:
            self._reject("n_posterior_layers", "the CVAE posterior needs >= 1 layer")

    def _check_vision(self):
        if self.backbone_stages not in (1, 2, 3, 4):
            self._reject("backbone_stages", "ResNet-18 has stages 1-4")
        stages = range(1, self.backbone_stages + 1)
        distinct = len(set(self.film_stages)) == len(self.film_stages)
        if not distinct or any(s not in stages for s in self.film_stages):
            self._reject("film_stages", f"distinct stages within 1..{self.backbone_stages}")
        if self.backbone_weights is not None and self.backbone_width != 64:
            self._reject("backbone_weights", "pretrained ResNet-18 weights need backbone_width=64")
        if self.image_tokens == "spatial_softmax" and self.token_dim % 2:
            self._reject("token_dim", "spatial-softmax tokens need an even width (x, y)")
        if self.goal_image and self.goal_encoder == "frozen":
            if self.backbone_weights is None:
                self._reject(
                    "goal_encoder",
                    "a frozen randomly initialised goal encoder is meaningless; "
                    "use 'shared' or 'trainable', or set backbone_weights",
                )
            if self.backbone_stages != 4:
                self._reject("goal_encoder", "the frozen ImageNet encoder has all 4 stages")
        if self.goal_image and self.image_tokens != "feature_map":
            self._reject("goal_image", "goal tokens need image_tokens='feature_map'")

    def _check_trunk(self):
        if self.trunk == "encoder_decoder":
            if self.n_encoder_layers < 1:
                self._reject("n_encoder_layers", "the encoder-decoder trunk needs >= 1")
            if self.token_dim != self.d_model:
                self._reject("token_dim", f"the encoder-decoder trunk needs d_model={self.d_model}")
            if self.image_tokens != "feature_map":
                self._reject("image_tokens", "the encoder-decoder trunk needs 'feature_map'")
        else:
            if self.n_encoder_layers != 0:
                self._reject("n_encoder_layers", "the causal trunk is decoder-only: 0")
            if self.use_cvae:
                self._reject("use_cvae", "the causal trunk (BAKU) has a deterministic head: False")
        if self.foresight:
            if not self.goal_image:
                self._reject("foresight", "the FA head predicts goal tokens: needs goal_image=True")
            if self.trunk != "encoder_decoder":
                self._reject("foresight", "the FA head reads a decoder query (encoder_decoder)")
            if self.foresight_weight <= 0:
                self._reject("foresight_weight", "must be > 0 with foresight on")

    @property
    def uses_language(self) -> bool:
        return self.language_token or bool(self.film_stages)

    # Serialisation ---------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["features"]["cameras"] = list(self.features.cameras)
        data["features"]["image_size"] = list(self.features.image_size)
        if self.features.crop is not None:
            data["features"]["crop"] = list(self.features.crop)
        data["film_stages"] = list(self.film_stages)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        return from_mapping(cls, dict(data))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_json(cls, text: str) -> PolicyConfig:
        return cls.from_dict(json.loads(text))

    # Presets ---------------------------------------------------------------------------

    @classmethod
    def preset(cls, policy: str, preset: str = "paper") -> PolicyConfig:
        """The named policy at the "paper" (reference), "cpu" (2-core budget),
        "cpu_precise" (the cpu preset plus docs/cpu_recipe.md's training and evaluation
        settings for the precise block tasks) or "cpu_goal" (cpu_precise plus, for the
        goal-image policies, the goal as a difference from the first frame and instruction
        dropout: docs/cpu_recipe.md's final recipe) preset.

        Change cameras or image size to the data's with ``dataclasses.replace``.
        """
        if policy not in POLICIES:
            raise ValueError(f"unknown policy {policy!r}; known policies: {', '.join(POLICIES)}")
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; known presets: {', '.join(PRESETS)}")
        config = cls(policy=policy, **_PAPER_DIFFERENCES[policy])
        if preset in ("cpu", "cpu_precise", "cpu_goal"):
            config = dataclasses.replace(config, **_CPU_DIFFERENCES[config.trunk])
        if preset in ("cpu_precise", "cpu_goal"):
            # BAKU's 10-step chunks cap its period at 10.
            query_every = min(_CPU_PRECISE_DIFFERENCES["query_every"], config.features.chunk_size)
            config = dataclasses.replace(config, **{**_CPU_PRECISE_DIFFERENCES, "query_every": query_every})
        if preset == "cpu_goal" and config.goal_image:
            config = dataclasses.replace(
                config,
                features=dataclasses.replace(config.features, goal_difference=True),
                instruction_dropout=_CPU_GOAL_INSTRUCTION_DROPOUT,
            )
        return config


# How each policy's paper preset differs from FoAM's (policy.md section 5).
_PAPER_DIFFERENCES: dict[str, dict[str, Any]] = {
    "foam": {},
    "foam_no_fa": {"foresight": False},
    # ACT with goal tokens: no language anywhere, plain ResNet-18.
    "gimg_act": {"foresight": False, "film_stages": (), "language_token": False},
    # RoboAgent's MT-ACT: FiLM + token, no goal image, CVAE posterior over actions only.
    "mt_act": {"foresight": False, "goal_image": False, "posterior_uses_qpos": False},
    # BAKU with its deterministic head. Its release keeps ResNet-18 stages 1-2 (~8.8M
    # parameters in all at one camera); FoAM's Table I reports 11M, which keeping stage 3
    # reproduces (11.5M), so that is the reference we follow.
    "baku": {
        "features": PolicyFeatures(chunk_size=10),
        "backbone_stages": 3,
        "backbone_norm": "group",
        "backbone_weights": None,
        "film_stages": (1, 2, 3),
        "film_placement": "after_block",
        "image_tokens": "spatial_softmax",
        "language_projection": "mlp",
        "goal_image": False,
        "trunk": "causal",
        "d_model": 256,
        "n_heads": 4,
        "ffn_dim": 1024,
        "n_encoder_layers": 0,
        "n_decoder_layers": 8,
        "use_cvae": False,
        "foresight": False,
        "action_loss": "mse",
        "lr": 1e-4,
        "backbone_lr": 1e-4,
    },
}

# The cpu preset: every policy at the same reduced inputs and backbone, so comparisons stay
# fair within a 2-core budget. Measured on 2 threads, batch 32, forward+backward+AdamW:
# attention over the k decoder queries and the k-token CVAE posterior dominate, so k = 450
# at width 256 ran at ~3-8 samples/s; k = 100 at width 128 with a quarter-width ResNet runs
# tens of samples/s. Dropout is off: tens of minutes on CPU see less than an epoch, and its
# masks over k x k attention maps cost a fifth of a step. No ImageNet weights are assumed
# offline, hence a trainable goal encoder shared with the observations.
_CPU_COMMON: dict[str, Any] = {
    "features": PolicyFeatures(image_size=(96, 128), chunk_size=100),
    "backbone_width": 16,
    "backbone_weights": None,
    "goal_encoder": "shared",
    "dropout": 0.0,
    "lr": 1e-4,
    "backbone_lr": 1e-4,
}
_CPU_DIFFERENCES: dict[str, dict[str, Any]] = {
    "encoder_decoder": {
        **_CPU_COMMON,
        "backbone_norm": "batch",
        "token_dim": 128,
        "d_model": 128,
        "n_heads": 4,
        "ffn_dim": 512,
        "n_encoder_layers": 2,
        "n_decoder_layers": 3,
        "n_posterior_layers": 2,
    },
    # BAKU's trunk is already small and sees four tokens; only inputs and backbone shrink.
    "causal": {**_CPU_COMMON, "features": PolicyFeatures(image_size=(96, 128), chunk_size=10)},
}

# cpu_precise: what docs/cpu_recipe.md measured on Pick Color Blocks on top of the cpu preset.
# The workspace crop and input size are not here: they depend on where the scenarios' props
# sit in the head frame (the table crop cuts off the cabinet's top drawer), so the recipe
# sets them per benchmark subset with --set features.crop=... features.image_size=....
_CPU_PRECISE_DIFFERENCES: dict[str, Any] = {
    "image_shift": 4,
    "start_tolerance": 0.02,
    "query_every": 25,
}

# cpu_goal: docs/cpu_recipe.md's final recipe. Only a policy with a goal image changes: without
# one there is no goal to difference, and dropping MT-ACT's or BAKU's only task signal leaves
# half their samples unconditioned (MT-ACT: 83.8% -> 29.4% seen, row mtact_gd_dropout). On
# Gimg-ACT, which has no instruction, the dropout is a no-op kept so its config is the one measured.
_CPU_GOAL_INSTRUCTION_DROPOUT = 0.5
