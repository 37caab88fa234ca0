"""FoamPolicy: the wrapper around PolicyCore that owns normalisation, losses, inference,
optimiser parameter groups and checkpoints.

Batch contract (a dict of tensors, as the dataset yields it):
    images                (B, n_cam, 3, H, W) float32 in [0, 1]
    qpos                  (B, state_dim) float32, raw
    goal_image            (B, 3, H, W) float32 in [0, 1]        goal-conditioned policies
    instruction_embedding (B, 384) float32, L2-normalised MiniLM  language-conditioned policies
    action                (B, k, action_dim) float32, raw        training only
    action_pad            (B, k) bool, True = padded step        training only
    goal_index            (B,) int64, goal-aligned query          training with foresight
    task_id               (B,) int64                              not used by the network

A checkpoint folder holds config.json (the full PolicyConfig), model.safetensors (the core's
weights, frozen goal encoder included) and stats.json (normalisation statistics); no pickle.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from foam.errors import CHECKPOINT_FIX, InputFileError, reading
from foam.policy.config import LANGUAGE_EMBEDDING_DIM, PolicyConfig, PolicyFeatures
from foam.policy.augment import drop_instructions, random_shift
from foam.policy.core import PolicyCore

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
STATS_FILE = "stats.json"
# Dimensions that barely move (a resting arm, a gripper never used) would otherwise be scaled
# up by 1/std; ACT clips the same way.
STD_FLOOR = 1e-2
# Per-dimension RMS spread of the training instructions below which it is not divided by.
INSTRUCTION_SCALE_FLOOR = 1e-2
FORESIGHT_HUBER_DELTA = 1.0


class CheckpointMismatchError(InputFileError):
    """A checkpoint's files disagree with each other (weights vs config, stats vs features)."""


@dataclass(frozen=True)
class NormalizationStats:
    """Per-dimension mean and std of qpos and action, from the training data."""

    qpos_mean: tuple[float, ...]
    qpos_std: tuple[float, ...]
    action_mean: tuple[float, ...]
    action_std: tuple[float, ...]
    # The training instructions' mean embedding and RMS spread (empty: not computed).
    instruction_mean: tuple[float, ...] = ()
    instruction_scale: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "instruction_scale", float(self.instruction_scale))
        if not (math.isfinite(self.instruction_scale) and self.instruction_scale > 0):
            raise ValueError(f"normalisation stats instruction_scale must be > 0, got "
                             f"{self.instruction_scale}")
        for name in ("qpos_mean", "qpos_std", "action_mean", "action_std", "instruction_mean"):
            values = tuple(float(v) for v in getattr(self, name))
            object.__setattr__(self, name, values)
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"normalisation stats {name} has non-finite values: {values}")
        for name in ("qpos_std", "action_std"):
            if any(v < 0 for v in getattr(self, name)):
                raise ValueError(f"normalisation stats {name} has negative values")
        for feature in ("qpos", "action"):
            if len(getattr(self, f"{feature}_mean")) != len(getattr(self, f"{feature}_std")):
                raise ValueError(f"normalisation stats: {feature} mean and std differ in length")

    @classmethod
    def from_dict(cls, data: Mapping[str, Mapping[str, Sequence[float]]]) -> NormalizationStats:
        """From ``{"qpos": {"mean": [...], "std": [...]}, "action": {...}}``; other keys
        (min, max, other features, as in LeRobot's stats.json) are ignored."""
        try:
            qpos, action = data["qpos"], data["action"]
            instruction = data.get("instruction", {"mean": (), "scale": 1.0})
            return cls(qpos["mean"], qpos["std"], action["mean"], action["std"],
                       instruction["mean"], instruction["scale"])
        except KeyError as missing:
            raise ValueError(
                f"normalisation stats need qpos and action mean and std; missing {missing}"
            ) from None

    def to_dict(self) -> dict[str, dict[str, list[float]]]:
        return {
            "qpos": {"mean": list(self.qpos_mean), "std": list(self.qpos_std)},
            "action": {"mean": list(self.action_mean), "std": list(self.action_std)},
            **({"instruction": {"mean": list(self.instruction_mean),
                                "scale": self.instruction_scale}}
               if self.instruction_mean else {}),
        }

    def with_instructions(self, embeddings: np.ndarray) -> NormalizationStats:
        """These stats plus the mean and RMS spread of the (n, 384) training instructions."""
        embeddings = np.asarray(embeddings, dtype=np.float64)
        mean = embeddings.mean(axis=0)
        spread = float(np.sqrt(((embeddings - mean) ** 2).mean()))
        # One instruction has no spread; the floor keeps a new instruction's offset moderate.
        return dataclasses.replace(self, instruction_mean=tuple(mean),
                                   instruction_scale=max(spread, INSTRUCTION_SCALE_FLOOR))

    def check_matches(self, features: PolicyFeatures) -> None:
        if self.instruction_mean and len(self.instruction_mean) != LANGUAGE_EMBEDDING_DIM:
            raise ValueError(
                f"normalisation stats have a {len(self.instruction_mean)}-d instruction mean, "
                f"embeddings are {LANGUAGE_EMBEDDING_DIM}-d")
        sizes = (len(self.qpos_mean), len(self.action_mean))
        if sizes != (features.state_dim, features.action_dim):
            raise ValueError(
                f"normalisation stats are for qpos {sizes[0]} / action {sizes[1]} dimensions, the "
                f"config has state_dim={features.state_dim} / action_dim={features.action_dim}"
            )

    @classmethod
    def identity(cls, features: PolicyFeatures) -> NormalizationStats:
        """Mean 0, std 1: for building a model without data (tests, parameter counts)."""
        s, a = features.state_dim, features.action_dim
        return cls((0.0,) * s, (1.0,) * s, (0.0,) * a, (1.0,) * a)


class FoamPolicy(nn.Module):
    """Any of the five policies: ``FoamPolicy(PolicyConfig.preset("foam"), stats)``.

    Args:
        config: the policy's configuration.
        stats: qpos/action statistics; saved with the checkpoint.
        load_backbone_weights: load ``config.backbone_weights`` into fresh ResNets.
    """

    def __init__(
        self, config: PolicyConfig, stats: NormalizationStats, load_backbone_weights: bool = True
    ):
        super().__init__()
        stats.check_matches(config.features)
        self.config = config
        self.stats = stats
        self.core = PolicyCore(config, load_backbone_weights)
        # Statistics live in stats.json, not in the state dict: one source of truth.
        for name in ("qpos_mean", "qpos_std", "action_mean", "action_std"):
            values = torch.tensor(getattr(stats, name))
            if name.endswith("std"):
                values = values.clamp(min=STD_FLOOR)
            self.register_buffer(name, values, persistent=False)
        if config.instruction_norm and config.uses_language:
            if not stats.instruction_mean:
                raise ValueError(
                    "instruction_norm=True needs the training instructions' statistics "
                    "(NormalizationStats.with_instructions); these stats have none")
            self.register_buffer("instruction_mean", torch.tensor(stats.instruction_mean),
                                 persistent=False)

    def normalize_instruction(self, embedding: torch.Tensor | None) -> torch.Tensor | None:
        """The embedding as the network sees it: centred and scaled under instruction_norm."""
        if embedding is None or not (self.config.instruction_norm and self.config.uses_language):
            return embedding
        return (embedding - self.instruction_mean) / self.stats.instruction_scale

    # Normalisation ----------------------------------------------------------------------

    def normalize_qpos(self, qpos: torch.Tensor) -> torch.Tensor:
        return (qpos - self.qpos_mean) / self.qpos_std

    def normalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.action_mean) / self.action_std

    def unnormalize_action(self, action: torch.Tensor) -> torch.Tensor:
        return action * self.action_std + self.action_mean

    # Training ---------------------------------------------------------------------------

    def forward(
        self, batch: Mapping[str, torch.Tensor], prior_latent: bool = False
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss and its terms: {"loss", "l1" (or "mse"), "kl"?, "foresight"?}.

        ``prior_latent`` decodes from z = 0, as inference does, instead of from the CVAE
        posterior, which sees the target actions: a loss that is low only with the posterior
        means the latent, not the observation, carries what the policy needs (no "kl" term).
        """
        c = self.config
        self._check_batch(batch, training=True)
        action_pad = batch["action_pad"]
        target = self.normalize_action(batch["action"])
        images, goal_image = batch["images"], batch.get("goal_image")
        instruction = self.normalize_instruction(batch.get("instruction_embedding"))
        if self.training:
            if c.image_shift:
                images, goal_image = random_shift(images, goal_image, c.image_shift)
            if c.instruction_dropout and instruction is not None:
                instruction = drop_instructions(instruction, c.instruction_dropout)
        output = self.core(
            images=images,
            qpos=self.normalize_qpos(batch["qpos"]),
            instruction=instruction,
            goal_image=goal_image,
            actions=None if prior_latent else target,
            action_pad=action_pad,
            goal_index=batch.get("goal_index") if c.foresight else None,
        )
        terms: dict[str, torch.Tensor] = {}
        # Losses in fp32 whatever autocast did to the network.
        error = output.actions.float() - target
        error = error.abs() if c.action_loss == "l1" else error.square()
        valid = (~action_pad).unsqueeze(-1).to(error.dtype)
        # A mean over real steps only; ACT averaged over padded steps too, diluting the loss.
        terms[c.action_loss] = (error * valid).sum() / (valid.sum() * error.shape[-1]).clamp(min=1)
        loss = c.action_weight * terms[c.action_loss]
        if output.mu is not None:
            mu, logvar = output.mu.float(), output.logvar.float()
            terms["kl"] = (-0.5 * (1 + logvar - mu.square() - logvar.exp())).sum(-1).mean()
            loss = loss + c.kl_weight * terms["kl"]
        if c.foresight:
            goal = output.foresight_target.float()
            if c.foresight_stop_gradient:
                goal = goal.detach()
            predicted = output.foresight.float()
            terms["foresight"] = F.huber_loss(predicted, goal, delta=FORESIGHT_HUBER_DELTA)
            loss = loss + c.foresight_weight * terms["foresight"]
        return loss, {"loss": loss.item(), **{name: value.item() for name, value in terms.items()}}

    def parameter_groups(self) -> list[dict]:
        """AdamW groups: the image backbone at ``backbone_lr``, everything else at ``lr``.

        ``torch.optim.AdamW(policy.parameter_groups())`` is ready to use.
        """
        backbone = self.core.backbone_parameters()
        backbone_ids = {id(p) for p in backbone}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in backbone_ids]
        c = self.config
        return [
            {"name": "main", "params": rest, "lr": c.lr, "weight_decay": c.weight_decay},
            {
                "name": "backbone",
                "params": backbone,
                "lr": c.backbone_lr,
                "weight_decay": c.weight_decay,
            },
        ]

    # Inference --------------------------------------------------------------------------

    @torch.no_grad()
    def predict_chunk(
        self, batch: Mapping[str, torch.Tensor], goal_tokens: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The next k actions, raw units, (B, k, action_dim) float32; z = 0 and no dropout.

        ``goal_tokens`` from :meth:`encode_goal` replace ``batch["goal_image"]``: a rollout
        encodes its goal once instead of at every query. Temporal aggregation over successive
        chunks is ``foam.policy.aggregation``'s job.
        """
        self._check_batch(batch, training=False, goal_encoded=goal_tokens is not None)
        with self._evaluating():
            output = self.core(
                images=batch["images"],
                qpos=self.normalize_qpos(batch["qpos"]),
                instruction=self.normalize_instruction(batch.get("instruction_embedding")),
                goal_image=None if goal_tokens is not None else batch.get("goal_image"),
                goal_tokens=goal_tokens,
            )
        return self.unnormalize_action(output.actions.float())

    @torch.no_grad()
    def encode_goal(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor | None:
        """The goal tokens of ``batch["goal_image"]`` (and its instruction, which FiLM uses
        where the goal shares the observation encoder); None for a policy without goals."""
        if not self.config.goal_image:
            return None
        if "goal_image" not in batch:
            raise KeyError(f"policy {self.config.policy!r} needs batch['goal_image'] to encode")
        self._check_batch(batch, training=False, check=("goal_image", "instruction_embedding"))
        with self._evaluating():
            return self.core.encode_goal(
                batch["goal_image"], self.normalize_instruction(batch.get("instruction_embedding")))

    def cast_matmul_weights(self, dtype: torch.dtype = torch.bfloat16) -> FoamPolicy:
        """Store, once, the weights autocast would cast to ``dtype`` at every call.

        For inference under ``torch.autocast(..., dtype=dtype)`` only: the Linear, Conv2d and
        attention-projection weights and biases are what autocast casts before each matmul or
        convolution, so casting them ahead gives the same numbers without re-casting 86 M
        weights per query (35 of 205 ms at the paper preset on CPU). Everything else (norms,
        embeddings, statistics) stays float32. Not for training: the float32 weights are gone.
        """
        from foam.policy.attention import MultiheadAttention

        for module in self.core.modules():
            if isinstance(module, (nn.Linear, nn.Conv2d)):
                module.to(dtype)
            elif isinstance(module, MultiheadAttention):
                module.in_proj_weight.data = module.in_proj_weight.data.to(dtype)
                module.in_proj_bias.data = module.in_proj_bias.data.to(dtype)
        return self

    @contextlib.contextmanager
    def _evaluating(self):
        # Switching modes walks every module (~1 ms at the paper preset): only when needed.
        was_training = self.training
        if was_training:
            self.eval()
        try:
            yield
        finally:
            if was_training:
                self.train()

    def _check_batch(
        self,
        batch: Mapping[str, torch.Tensor],
        training: bool,
        goal_encoded: bool = False,
        check: tuple[str, ...] | None = None,
    ) -> None:
        """Shapes against the config, so a wrong camera list or image size fails by name.

        ``check`` limits the test to those keys."""
        c, f = self.config, self.config.features
        h, w = f.image_size
        sized = batch.get("qpos", batch.get("goal_image"))
        b = sized.shape[0] if sized is not None else None
        expected = {"images": (b, len(f.cameras), 3, h, w), "qpos": (b, f.state_dim)}
        if c.goal_image and not goal_encoded:
            expected["goal_image"] = (b, 3, h, w)
        if c.uses_language:
            expected["instruction_embedding"] = (b, LANGUAGE_EMBEDDING_DIM)
        if training:
            expected["action"] = (b, f.chunk_size, f.action_dim)
            expected["action_pad"] = (b, f.chunk_size)
            if c.foresight:
                expected["goal_index"] = (b,)
        if check is not None:
            expected = {key: shape for key, shape in expected.items() if key in check}
        for key, shape in expected.items():
            if key not in batch:
                raise KeyError(
                    f"policy {c.policy!r} needs batch[{key!r}] of shape {shape}; "
                    f"got keys {sorted(batch)}"
                )
            if tuple(batch[key].shape) != shape:
                raise ValueError(
                    f"batch[{key!r}] has shape {tuple(batch[key].shape)}, "
                    f"policy {c.policy!r} expects {shape}"
                )
        if training and c.foresight:
            index = batch["goal_index"]
            if index.min() < 0 or index.max() >= f.chunk_size:
                raise ValueError(
                    f"batch['goal_index'] must lie in [0, {f.chunk_size}); got {index.tolist()}"
                )

    # Parameters -------------------------------------------------------------------------

    def num_parameters(self) -> dict[str, int]:
        return count_parameters(self.core)

    # Checkpoints ------------------------------------------------------------------------

    def save_pretrained(self, directory: str | Path) -> Path:
        """Write config.json, model.safetensors and stats.json into ``directory``."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        (directory / CONFIG_FILE).write_text(self.config.to_json() + "\n")
        (directory / STATS_FILE).write_text(json.dumps(self.stats.to_dict(), indent=2) + "\n")
        state = {
            key: value.detach().contiguous().cpu() for key, value in self.core.state_dict().items()
        }
        save_file(state, directory / WEIGHTS_FILE, metadata={"policy": self.config.policy})
        return directory

    @classmethod
    def from_pretrained(
        cls, directory: str | Path, device: str | torch.device = "cpu"
    ) -> FoamPolicy:
        """Load a folder written by ``save_pretrained``.

        A damaged file raises InputFileError, files that disagree CheckpointMismatchError,
        each naming the file and what to do.
        """
        directory = Path(directory)
        config, stats = read_checkpoint(directory)
        policy = cls(config, stats, load_backbone_weights=False)
        with reading(directory / WEIGHTS_FILE, CHECKPOINT_FIX):
            state = load_file(directory / WEIGHTS_FILE)
        _check_weights(directory, config, policy.core.state_dict(), state)
        policy.core.load_state_dict(state)
        return policy.to(device)


def read_checkpoint(directory: str | Path) -> tuple[PolicyConfig, NormalizationStats]:
    """The config and stats of a checkpoint folder, checked against each other.

    Raises FileNotFoundError for a folder that lacks a checkpoint's files, InputFileError for
    a damaged file and CheckpointMismatchError for stats that do not fit the config.
    """
    directory = Path(directory)
    missing = [name for name in (CONFIG_FILE, WEIGHTS_FILE, STATS_FILE)
               if not (directory / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{directory} is not a policy checkpoint: missing "
                                f"{', '.join(missing)}; {CHECKPOINT_FIX}")
    with reading(directory / CONFIG_FILE, CHECKPOINT_FIX, CheckpointMismatchError):
        config = PolicyConfig.from_json((directory / CONFIG_FILE).read_text())
    stats_path = directory / STATS_FILE
    with reading(stats_path, CHECKPOINT_FIX):
        stats = NormalizationStats.from_dict(json.loads(stats_path.read_text()))
    try:
        stats.check_matches(config.features)
    except ValueError as error:
        raise CheckpointMismatchError(stats_path, str(error), CHECKPOINT_FIX) from error
    return config, stats


def check_checkpoint(directory: str | Path) -> PolicyConfig:
    """Everything :meth:`FoamPolicy.from_pretrained` checks, without reading any weight.

    The network is built on the meta device and compared with the safetensors header, which
    also catches a truncated file; evaluation calls this once before starting its workers.
    """
    from safetensors import safe_open

    directory = Path(directory)
    config, _ = read_checkpoint(directory)
    with torch.device("meta"):
        expected = PolicyCore(config, load_backbone_weights=False).state_dict()
    path = directory / WEIGHTS_FILE
    with reading(path, CHECKPOINT_FIX), safe_open(str(path), framework="pt") as file:
        found = {key: torch.empty(file.get_slice(key).get_shape(), device="meta")
                 for key in file.keys()}
    _check_weights(directory, config, expected, found)
    return config


def _check_weights(directory: Path, config: PolicyConfig, expected: Mapping[str, torch.Tensor],
                   found: Mapping[str, torch.Tensor]) -> None:
    problems = _state_dict_differences(expected, found)
    if problems:
        raise CheckpointMismatchError(
            directory / WEIGHTS_FILE,
            f"does not match {CONFIG_FILE} (policy {config.policy!r}): " + "; ".join(problems),
            CHECKPOINT_FIX)


def _state_dict_differences(
    expected: Mapping[str, torch.Tensor], found: Mapping[str, torch.Tensor], shown: int = 5
) -> list[str]:
    """What keeps ``found`` from loading where ``expected`` is, at most ``shown`` per kind."""
    problems = []
    missing = sorted(set(expected) - set(found))
    unexpected = sorted(set(found) - set(expected))
    reshaped = [
        f"{key} {tuple(found[key].shape)} vs {tuple(expected[key].shape)}"
        for key in sorted(set(expected) & set(found))
        if found[key].shape != expected[key].shape
    ]
    kinds = (
        ("missing", missing),
        ("unexpected", unexpected),
        ("shape differs (file vs config)", reshaped),
    )
    for label, items in kinds:
        if items:
            more = f" and {len(items) - shown} more" if len(items) > shown else ""
            problems.append(f"{len(items)} {label}: {', '.join(items[:shown])}{more}")
    return problems


def count_parameters(core: PolicyCore) -> dict[str, int]:
    """Trainable parameters in training, and those kept at inference (FA head dropped).

    As in the paper's accounting, the CVAE posterior stays counted at inference (it is part of
    the checkpoint, though z = 0 there); the frozen goal encoder is not trainable, so not counted.
    """
    trainable = sum(p.numel() for p in core.parameters() if p.requires_grad)
    dropped = sum(p.numel() for p in core.training_only_parameters())
    return {"trainable_params": trainable, "inference_params": trainable - dropped}


def policy_info(policy: str, preset: str = "paper") -> dict:
    """``{"policy", "preset", "trainable_params", "inference_params"}`` without any data.

    The model is built on the meta device: no memory for weights, no weight files needed.
    """
    config = PolicyConfig.preset(policy, preset)
    with torch.device("meta"):
        core = PolicyCore(config, load_backbone_weights=False)
    return {"policy": policy, "preset": preset, **count_parameters(core)}
