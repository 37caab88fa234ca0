"""What a training run is: ``TrainConfig`` (``foam train``'s flags), ``TrainResult`` (what a
``train`` call did), and the checks that an output folder may be written to or resumed with
these settings. ``foam.train`` is the loop; ``foam.train_io`` the files it writes.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from foam.data.episode import DatasetInfo
from foam.errors import InputFileError
from foam.policy.config import POLICIES, PRESETS, PolicyConfig, PolicyFeatures, from_mapping
from foam.policy.policy import CONFIG_FILE
from foam.train_io import (
    CHECKPOINTS_DIR,
    LAST,
    LOSS_PLOT,
    TENSORBOARD_DIR,
    TRAIN_CONFIG_FILE,
    TRAIN_LOG,
    last_checkpoint,
    reading_state,
)

MIXED_PRECISIONS = ("no", "bf16")
SCHEDULES = ("constant", "cosine")
# Fields that steer a run without changing what it computes: they may differ on resume.
RUN_CONTROL_FIELDS = frozenset(
    {"data", "out", "steps", "resume", "log_every", "save_every", "eval_every", "val_batches",
     "num_workers", "wandb", "cpu", "step_in_backward", "keep_last"}
)


# Validation's action loss decoded from z = 0 (as at inference) is logged as val_prior_l1.
PRIOR_PREFIX = "prior_"


GENERATED_PREFIX = "generated:"


class ResumeMismatchError(ValueError):
    """``resume=True`` with settings that differ from the run being resumed."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Field names match ``foam train``'s flags.

    Attributes:
        policy: "foam", "foam_no_fa", "gimg_act", "mt_act" or "baku".
        data: folder of ``.hdf5`` episodes (``foam record``).
        out: the run's output folder (layout in the module docstring).
        preset: one of ``PolicyConfig``'s presets: "paper", "cpu", "cpu_precise", "cpu_goal".
        steps: total optimizer steps of the run, counting those before a resume.
        batch_size: samples per process per micro-batch; an optimizer step sees
            ``batch_size * processes * gradient_accumulation_steps`` samples.
        gradient_accumulation_steps: micro-batches per optimizer step.
        lr: overrides the preset's learning rate (everything but the image backbone).
        backbone_lr: overrides the preset's image-backbone learning rate.
        schedule: "constant" (ACT, FoAM) or "cosine" decay to 0 at ``steps``. Under "cosine",
            resuming with another ``steps`` stretches the rest of the decay.
        warmup_steps: linear warm-up from 0 over this many steps (0 = none).
        grad_clip_norm: clip the global gradient norm to this (None = no clipping, as ACT).
        step_in_backward: update each parameter as soon as its gradient is complete and free
            that gradient (:func:`step_in_backward`); the same weights, less memory. None =
            where the gradients would take >= 256 MiB (the paper preset) and the run allows it:
            one process, no gradient accumulation, no clipping.
        log_every: steps between train_log.jsonl records (averages over those steps).
        save_every: steps between checkpoints; the last step is always saved.
        eval_every: steps between validation losses (0 = only at the last step).
        val_batches: validation batches per evaluation, spread evenly over the val split.
        seed: seeds the model initialisation, the data order, dropout/CVAE noise and (unless
            ``split_seed`` is given) the train/val split.
        split_seed: seeds the train/val split alone (None = ``seed``): runs with other ``seed``
            but one ``split_seed`` train on the same episodes, so their spread is the training's.
        val_fraction: share of each task's episodes held out for validation.
        num_workers: DataLoader worker processes (0 = load in the training process).
        mixed_precision: "no" (fp32) or "bf16" autocast.
        resume: continue the run in ``out`` from ``checkpoints/last``.
        wandb: also log to Weights & Biases (needs ``pip install wandb``).
        cpu: train on the CPU even where a GPU is visible.
        keep_last: keep only the newest this many step checkpoints (None = all of them).
        goal_source: None trains on the recorded goal images; ``"generated:CKPT"`` on goals
            imagined by that ``foam imagine`` checkpoint from each episode's first frame and
            instruction (VLM-FoAM), generated once and cached beside the data.
        policy_overrides: PolicyConfig fields to change from the preset, e.g.
            ``{"d_model": 64, "features": {"chunk_size": 20}}``; shapes the data fixes
            (state and action sizes) come from the episodes.
    """

    policy: str
    data: str
    out: str
    preset: str = "paper"
    steps: int = 10_000
    batch_size: int = 8
    gradient_accumulation_steps: int = 1
    lr: float | None = None
    backbone_lr: float | None = None
    schedule: str = "constant"
    warmup_steps: int = 0
    grad_clip_norm: float | None = None
    step_in_backward: bool | None = None
    log_every: int = 10
    save_every: int = 1000
    eval_every: int = 500
    val_batches: int = 8
    seed: int = 0
    split_seed: int | None = None
    val_fraction: float = 0.1
    num_workers: int = 1
    mixed_precision: str = "no"
    resume: bool = False
    wandb: bool = False
    cpu: bool = False
    keep_last: int | None = None
    goal_source: str | None = None
    policy_overrides: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "data", str(self.data))
        object.__setattr__(self, "out", str(self.out))
        # Through JSON once, so a config built in Python equals the one read back on resume.
        try:
            overrides = json.loads(json.dumps(self.policy_overrides))
        except TypeError as error:
            raise ValueError(f"policy_overrides must be JSON-serialisable: {error}") from None
        object.__setattr__(self, "policy_overrides", overrides)
        choices = {"policy": POLICIES, "preset": PRESETS, "mixed_precision": MIXED_PRECISIONS,
                   "schedule": SCHEDULES}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r} is invalid: allowed: "
                                 f"{', '.join(allowed)}")
        minimums = {"steps": 1, "batch_size": 1, "gradient_accumulation_steps": 1, "log_every": 1,
                    "save_every": 1, "eval_every": 0, "val_batches": 1, "warmup_steps": 0,
                    "num_workers": 0}
        for name, minimum in minimums.items():
            value = getattr(self, name)
            if not isinstance(value, int) or value < minimum:
                raise ValueError(f"{name}={value!r} is invalid: need an integer >= {minimum}")
        if self.split_seed is not None and not isinstance(self.split_seed, int):
            raise ValueError(f"split_seed={self.split_seed!r} is invalid: need an integer (or None)")
        if self.keep_last is not None and (not isinstance(self.keep_last, int) or self.keep_last < 1):
            raise ValueError(f"keep_last={self.keep_last!r} is invalid: need an integer >= 1 (or None)")
        for name in ("lr", "backbone_lr", "grad_clip_norm"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{name}={value!r} is invalid: need a value > 0 (or None)")
        if self.step_in_backward and (self.gradient_accumulation_steps > 1
                                      or self.grad_clip_norm is not None):
            raise ValueError("step_in_backward=True needs every gradient only once: it cannot "
                             "be combined with gradient_accumulation_steps > 1 or "
                             "grad_clip_norm; drop one of them")
        if self.goal_source is not None and (not self.goal_source.startswith(GENERATED_PREFIX)
                                             or len(self.goal_source) == len(GENERATED_PREFIX)):
            raise ValueError(f"goal_source={self.goal_source!r} is invalid: give "
                             f"{GENERATED_PREFIX}CKPT (an imagination checkpoint) or leave it out")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction={self.val_fraction!r} is invalid: need 0 <= it < 1")
        self._check_overrides()

    def _check_overrides(self):
        known = {f.name for f in dataclasses.fields(PolicyConfig)} - {"policy"}
        unknown = sorted(set(self.policy_overrides) - known)
        if unknown:
            raise ValueError(f"policy_overrides has unknown PolicyConfig fields {unknown}; "
                             f"known: {sorted(known)}")
        features = self.policy_overrides.get("features", {})
        known_features = {f.name for f in dataclasses.fields(PolicyFeatures)}
        if not isinstance(features, dict) or set(features) - known_features:
            raise ValueError(f"policy_overrides['features'] must be a dict of PolicyFeatures "
                             f"fields ({sorted(known_features)}); got {features!r}")

    def policy_config(self, data: DatasetInfo) -> PolicyConfig:
        """The preset with this run's overrides and the data's state and action sizes."""
        base = PolicyConfig.preset(self.policy, self.preset)
        overrides = dict(self.policy_overrides)
        features = dataclasses.replace(
            base.features, state_dim=data.state_dim, action_dim=data.action_dim,
            **overrides.pop("features", {}),
        )
        if self.lr is not None:
            overrides["lr"] = self.lr
        if self.backbone_lr is not None:
            overrides["backbone_lr"] = self.backbone_lr
        return dataclasses.replace(base, features=features, **overrides)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        return from_mapping(cls, data)


@dataclass(frozen=True)
class TrainResult:
    """What one ``train`` call did; ``to_dict`` is its JSON form.

    ``train`` holds the loss terms averaged over the last logged window ({"loss", "l1", ...}),
    ``val`` the last validation terms ({"val_loss", ...}; empty without a val split).
    ``samples_per_s`` and ``data_time_fraction`` cover the steps this call ran.
    """

    out: str
    checkpoint: str
    policy: str
    preset: str
    start_step: int
    step: int
    train: dict[str, float]
    val: dict[str, float]
    samples_per_s: float
    data_time_fraction: float
    seconds: float
    trainable_params: int
    inference_params: int
    process_index: int = 0  # this process's rank; only rank 0 reports under DDP
    step_in_backward: bool = False  # parameters were updated during backward

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def summary(self) -> str:
        """The lines ``foam train`` prints."""
        if self.step == self.start_step:
            head = f"{self.out} is already at step {self.step}: nothing to train"
        else:
            head = (
                f"trained {self.policy} ({self.preset}) steps {self.start_step + 1}-{self.step} "
                f"in {self.seconds:.0f} s: {self.samples_per_s:.1f} samples/s, "
                f"{self.data_time_fraction:.1%} of step time waiting for data"
            )
            if self.train:
                head += f"; loss {self.train['loss']:.4f}"
            if self.val:
                head += f", val loss {self.val['val_loss']:.4f}"
        out = Path(self.out)
        return "\n".join([
            head,
            f"wrote {self.checkpoint} ({out / CHECKPOINTS_DIR / LAST})",
            f"wrote {out / TRAIN_LOG}, {out / LOSS_PLOT}, {out / TENSORBOARD_DIR}/",
        ])



def check_out_dir(out: Path, resume: bool) -> Path | None:
    """The checkpoint to resume from (None for a fresh run); refuses to overwrite a run."""
    has_run = (out / TRAIN_LOG).exists() or (out / CHECKPOINTS_DIR).exists()
    last = last_checkpoint(out)
    if not resume:
        if has_run and last is None:
            raise FileExistsError(
                f"{out} holds a training run without a checkpoint to resume from; delete it or "
                f"choose another --out"
            )
        if has_run:
            raise FileExistsError(
                f"{out} already holds a training run; pass --resume to continue it, "
                f"or choose another --out"
            )
        return None
    if last is None:
        link = out / CHECKPOINTS_DIR / LAST
        if link.is_symlink():  # its step folder is gone
            raise InputFileError(link, f"points to {os.readlink(link)}, which does not exist",
                                 "point it at an existing step folder (ln -sfn STEP "
                                 f"{link}) and resume from there")
        raise FileNotFoundError(
            f"nothing to resume in {out}: no {CHECKPOINTS_DIR}/{LAST}; drop --resume to start a run"
        )
    return last


def check_same_run(config: TrainConfig, checkpoint: Path) -> None:
    with reading_state(checkpoint / TRAIN_CONFIG_FILE):
        saved = TrainConfig.from_dict(json.loads((checkpoint / TRAIN_CONFIG_FILE).read_text()))
    differences = [
        f"{f.name}={getattr(saved, f.name)!r} (now {getattr(config, f.name)!r})"
        for f in dataclasses.fields(TrainConfig)
        if f.name not in RUN_CONTROL_FIELDS and getattr(saved, f.name) != getattr(config, f.name)
    ]
    if differences:
        raise ResumeMismatchError(
            f"cannot resume {config.out}: it was trained with {', '.join(differences)}; "
            f"resume with the same settings, or choose another --out for a new run"
        )


def check_same_policy(policy_config: PolicyConfig, checkpoint: Path) -> None:
    with reading_state(checkpoint / CONFIG_FILE):
        # Through PolicyConfig, so a field added since the checkpoint was written takes its
        # default, which is what that run computed with.
        saved = PolicyConfig.from_dict(json.loads((checkpoint / CONFIG_FILE).read_text())).to_dict()
    now = policy_config.to_dict()
    differences = [f"{k}={saved.get(k)!r} (now {now.get(k)!r})"
                   for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)]
    if differences:
        raise ResumeMismatchError(
            f"cannot resume {checkpoint.parent.parent}: its policy config differs: "
            f"{', '.join(differences)}; resume with the same settings or choose another --out"
        )
