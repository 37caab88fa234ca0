"""train(TrainConfig) -> TrainResult: policy training on accelerate, with exact resume.

One code path serves a laptop CPU and ``accelerate launch -m foam train ...`` on GPUs:
``accelerate.Accelerator`` places the model, runs DDP, bf16 autocast and gradient accumulation.

The output folder (interfaces.md, "Training output folder")::

    DIR/train_log.jsonl            one JSON object per logged step
    DIR/tb/                        TensorBoard events
    DIR/loss.png                   every loss term over the run, written at the end
    DIR/checkpoints/<step>/        config.json, model.safetensors, stats.json (FoamPolicy),
                                   instructions.safetensors (InstructionTable), train_config.json,
                                   dataset.json (the episodes' recorded shapes, fps and tasks)
    DIR/checkpoints/<step>/training_state/
                                   state.json (step, sampler position, data split, machine),
                                   optimizer.safetensors + optimizer.json, scheduler.json,
                                   rng_state_<rank>.json (python, numpy, torch, cuda)
    DIR/checkpoints/last           link to the newest <step> (a file naming it where links fail)

Nothing is pickled. A checkpoint is written into a temporary folder and renamed, so a crash
never leaves one that looks whole, and ``last`` moves only once its target is complete. The
files' names, readers and writers live in ``foam.train_io``, the run's settings and the
checks of its output folder in ``foam.train_config``; this module is the loop.

Exact resume. ``steps`` is the run's total; ``resume=True`` continues from ``last``. Everything
that decides the rest of the run is restored: weights, AdamW moments, scheduler, the data
stream's position (an endless seeded permutation stream, see ``ResumableSampler``) and the RNG
states the forward pass draws from (dropout masks, the CVAE's latent sample). So N steps in
one go and N/2 + resume + N/2 give bit-identical weights on CPU, on one kind of machine: a
resume on a CPU, thread count or torch of another kind (``foam.machine``) warns. Validation
runs under a forked, fixed-seed RNG, so evaluating more or less often never changes training.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import shutil
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from torch.utils.data import DataLoader, Sampler, default_collate

from foam.data.dataset import EpisodeDataset, ResumableSampler, default_cache_dir, split_episodes
from foam.data.episode import describe_episodes, episode_files, read_info
from foam.data.stats import load_or_compute_stats
from foam.machine import arithmetic_fingerprint, fingerprint_differences
from foam.policy.config import PolicyConfig
from foam.policy.language import InstructionTable
from foam.policy.policy import (
    STATS_FILE,
    WEIGHTS_FILE,
    FoamPolicy,
    NormalizationStats,
)
from foam.runtime import keep_freed_memory
from foam.train_config import (  # TrainConfig and TrainResult are part of foam.train's API too
    GENERATED_PREFIX,
    PRIOR_PREFIX,
    ResumeMismatchError,
    TrainConfig,
    TrainResult,
    check_out_dir,
    check_same_policy,
    check_same_run,
)
from foam.train_io import (  # read_log and the file names are part of foam.train's API too
    CHECKPOINTS_DIR,
    DATASET_FILE,
    INSTRUCTIONS_FILE,
    LAST,
    LOSS_PLOT,
    SCHEDULER_FILE,
    STATE_FILE,
    TENSORBOARD_DIR,
    TRAIN_CONFIG_FILE,
    TRAIN_LOG,
    TRAINING_STATE_DIR,
    RunLog,
    load_optimizer,
    plot_losses,
    point_last,
    read_log,
    reading_state,
    replace_dir,
    rng_state,
    save_optimizer,
    set_rng_state,
    step_name,
)

logger = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------
# Optimizer, schedule and data order


def make_optimizer(policy: FoamPolicy) -> torch.optim.AdamW:
    """AdamW over the policy's parameter groups (backbone at its own learning rate)."""
    # The fused kernel updates all parameters in one pass; the default per-tensor loop took
    # 12% of a paper-preset CPU step.
    return torch.optim.AdamW(policy.parameter_groups(), fused=True)


# Below this much gradient memory the per-parameter updates cost more time (~6% at the cpu
# preset) than the memory they save is worth.
STEP_IN_BACKWARD_MIN_BYTES = 256 * 2**20


def step_in_backward(optimizer: torch.optim.Optimizer) -> list:
    """Make ``loss.backward()`` update each parameter as soon as its gradient is complete, and
    free that gradient; returns the hook handles.

    PyTorch's optimizer step in backward: a training step then never holds every gradient at
    once next to the backward pass's activations (at the paper preset 0.61 GiB, and its peak
    drops from 4.2 to 3.7 GiB with the blocked foresight head). Each update is the one
    ``optimizer.step()`` would make, since AdamW's arithmetic is per tensor, so the weights are
    bit-identical; ``optimizer.step()`` after backward finds nothing left to do. Only valid
    where nothing needs all gradients together: no accumulation, no clipping, no DDP.
    """

    def update(parameter: torch.Tensor) -> None:
        optimizer.step()  # the only gradient present is this parameter's
        parameter.grad = None

    return [parameter.register_post_accumulate_grad_hook(update)
            for group in optimizer.param_groups for parameter in group["params"]]


def wants_step_in_backward(config: TrainConfig, policy: FoamPolicy, processes: int) -> bool:
    """Whether ``config`` trains ``policy`` with :func:`step_in_backward`."""
    allowed = (processes == 1 and config.gradient_accumulation_steps == 1
               and config.grad_clip_norm is None)
    if config.step_in_backward is None:
        trainable = sum(p.numel() * p.element_size() for p in policy.parameters()
                        if p.requires_grad)
        return allowed and trainable >= STEP_IN_BACKWARD_MIN_BYTES
    if config.step_in_backward and not allowed:
        raise ValueError(f"step_in_backward=True cannot run on {processes} processes, whose "
                         f"gradients DDP reduces together; leave it unset (auto) or False")
    return config.step_in_backward


def make_scheduler(optimizer: torch.optim.Optimizer, config: TrainConfig):
    """Linear warm-up, then constant or cosine decay to zero at ``config.steps``."""

    def factor(step: int) -> float:
        if step < config.warmup_steps:
            return (step + 1) / config.warmup_steps
        if config.schedule == "constant":
            return 1.0
        decay_steps = max(config.steps - config.warmup_steps, 1)
        progress = min((step - config.warmup_steps) / decay_steps, 1.0)
        return 0.5 * (1.0 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


class _ProcessShard(Sampler[int]):
    """This process's share of each global batch of an endless index stream.

    Global batch g is the next ``batch_size * world_size`` indices of ``stream``; rank r takes
    the r-th run of ``batch_size``. Every rank walks the same stream, so after n micro-batches
    the stream stands at ``n * batch_size * world_size`` whatever the rank.
    """

    def __init__(self, stream: ResumableSampler, batch_size: int, world_size: int, rank: int):
        self.stream = stream
        self.batch_size = batch_size
        self.world_size = world_size
        self.rank = rank

    def __iter__(self) -> Iterator[int]:
        indices = iter(self.stream)
        start = self.rank * self.batch_size
        while True:
            block = [next(indices) for _ in range(self.batch_size * self.world_size)]
            yield from block[start : start + self.batch_size]


# --------------------------------------------------------------------------------------------
# Training


def train(config: TrainConfig, instruction_table: InstructionTable | None = None) -> TrainResult:
    """Train ``config.policy`` on ``config.data`` into ``config.out`` (see the module docstring).

    ``instruction_table`` supplies precomputed instruction embeddings (default: embed the
    episodes' instructions with MiniLM); a resumed run uses its checkpoint's table.

    Raises FileExistsError when ``out`` holds a run and ``resume`` is off, FileNotFoundError
    when there is nothing to resume or no episodes, ResumeMismatchError when the resumed run
    was trained with other settings.
    """
    from accelerate import Accelerator

    keep_freed_memory()
    accelerator = Accelerator(
        mixed_precision=config.mixed_precision,
        gradient_accumulation_steps=config.gradient_accumulation_steps,
        cpu=config.cpu,
    )
    try:
        return _Run(config, accelerator, instruction_table).run()
    finally:
        _release_accelerator_state()


def _release_accelerator_state() -> None:
    # Accelerate keeps its settings in process-wide singletons and refuses a second Accelerator
    # with another mixed precision; clearing them lets one process (a notebook, the tests) run
    # several trainings. The distributed state (PartialState) is left alone.
    from accelerate.state import AcceleratorState, GradientState

    AcceleratorState._reset_state()
    GradientState._reset_state()


class _Run:
    """One ``train`` call: set-up, the step loop, validation, logging and checkpoints."""

    def __init__(
        self, config: TrainConfig, accelerator, instruction_table: InstructionTable | None
    ):
        self.config = config
        self.accelerator = accelerator
        self.device = accelerator.device
        self.out = Path(config.out)
        self.checkpoints = self.out / CHECKPOINTS_DIR
        self.resume_from = check_out_dir(self.out, config.resume)
        accelerator.wait_for_everyone()  # every rank checked before the main one writes
        if self.resume_from is not None:
            check_same_run(config, self.resume_from)
        self.instruction_table = instruction_table
        self.log: RunLog | None = None

    # Set-up ---------------------------------------------------------------------------------

    def _load_data(self) -> None:
        config = self.config
        files = episode_files(config.data)
        if not files:
            raise FileNotFoundError(
                f"no episodes (*.hdf5) in {config.data}; record some with "
                f"`foam record TASK --episodes N --out {config.data}`"
            )
        info = describe_episodes(files)
        self.dataset_info = info
        self.policy_config = config.policy_config(info)
        if self.resume_from is not None:
            check_same_policy(self.policy_config, self.resume_from)
        trained_size, recorded_size = self.policy_config.features.image_size, info.image_size
        if trained_size[0] > recorded_size[0] or trained_size[1] > recorded_size[1]:
            logger.warning("episodes are %dx%d but the policy trains at %dx%d: frames are "
                           "upsampled", *recorded_size, *trained_size)
        train_files, val_files = split_episodes(
            files, config.val_fraction, config.seed if config.split_seed is None else config.split_seed)
        self.split = {"train": [p.name for p in train_files], "val": [p.name for p in val_files]}

        if self.resume_from is not None:
            with reading_state(self.resume_from / INSTRUCTIONS_FILE):
                self.instruction_table = InstructionTable.load(self.resume_from / INSTRUCTIONS_FILE)
            with reading_state(self.resume_from / STATS_FILE):
                stats_data = json.loads((self.resume_from / STATS_FILE).read_text())
                NormalizationStats.from_dict(stats_data)
        elif self.instruction_table is None:
            self.instruction_table = InstructionTable.build(read_info(p).instruction for p in files)
        features = self.policy_config.features
        # The main process builds the stats and the frame cache; the others then read them.
        with self.accelerator.main_process_first():
            if self.resume_from is None:
                stats, _ = load_or_compute_stats(train_files, default_cache_dir(files))
                stats_data = stats.to_dict()
            self.stats = NormalizationStats.from_dict(stats_data)
            if self.resume_from is None:
                trained = sorted({read_info(p).instruction for p in train_files})
                self.stats = self.stats.with_instructions(self.instruction_table.stack(trained))
            goals = None
            if config.goal_source is not None:
                from foam.goal.imagine import ImaginedGoals

                goals = ImaginedGoals(config.goal_source.removeprefix(GENERATED_PREFIX))
                goals.prepare(files)
            options = dict(chunk_size=features.chunk_size, image_size=features.image_size,
                           instruction_embeddings=self.instruction_table, cameras=features.cameras,
                           task_names=info.tasks, cache_dir=default_cache_dir(files),
                           crop=features.crop, start_tolerance=self.policy_config.start_tolerance,
                           goal_source=goals, goal_difference=features.goal_difference, cache_files=files)
            self.train_set = EpisodeDataset(train_files, **options)
            # The val set reads a few fixed batches: a memory map of the shared cache, not a second copy.
            self.val_set = EpisodeDataset(val_files, **options, in_memory=False) if val_files else None

    def _build_model(self) -> None:
        config, accelerator = self.config, self.accelerator
        policy = FoamPolicy(self.policy_config, self.stats,
                            load_backbone_weights=self.resume_from is None)
        self.params = policy.num_parameters()
        optimizer = make_optimizer(policy)
        self.scheduler = make_scheduler(optimizer, config)
        # The scheduler stays unprepared: accelerate would step it once per process.
        self.model, self.optimizer = accelerator.prepare(policy, optimizer)
        self.policy: FoamPolicy = accelerator.unwrap_model(self.model)
        self.steps_in_backward = wants_step_in_backward(config, policy, accelerator.num_processes)
        if self.steps_in_backward:
            step_in_backward(optimizer)

        self.stream = ResumableSampler(len(self.train_set), seed=config.seed)
        self.start_step = 0
        if self.resume_from is not None:
            self._load_state(self.resume_from)
        self.loader = DataLoader(
            self.train_set,
            batch_size=config.batch_size,
            sampler=_ProcessShard(self.stream, config.batch_size, accelerator.num_processes,
                                 accelerator.process_index),
            num_workers=config.num_workers,
            pin_memory=self.device.type == "cuda",
            # Its own generator: iter() would otherwise draw worker seeds from the global RNG,
            # shifting every later dropout mask after a resume.
            generator=torch.Generator().manual_seed(config.seed),
        )
        self.val_indices = _val_batches(self.val_set, config) if self.val_set is not None else []

    def _load_state(self, checkpoint: Path) -> None:
        state_dir = checkpoint / TRAINING_STATE_DIR
        with reading_state(state_dir / STATE_FILE):
            state = json.loads((state_dir / STATE_FILE).read_text())
            sampler = {key: int(state["sampler"][key])
                       for key in ("seed", "num_samples", "epoch", "position")}
            state = {"split": state["split"], "world_size": int(state["world_size"]),
                     "sampler": sampler, "step": int(state["step"]),
                     "machine": dict(state.get("machine") or {})}
        if state["split"] != self.split:
            raise ResumeMismatchError(
                f"cannot resume {self.out}: the episodes in {self.config.data} split differently "
                f"from those it was trained on; resume with the same episodes or choose another "
                f"--out"
            )
        if state["world_size"] != self.accelerator.num_processes:
            raise ResumeMismatchError(
                f"cannot resume {self.out}: it was trained on {state['world_size']} processes, "
                f"this run has {self.accelerator.num_processes}; the batch per step would change"
            )
        saved_machine = state["machine"]  # empty in checkpoints older than the fingerprint
        differences = fingerprint_differences(saved_machine, arithmetic_fingerprint(self.device))
        if saved_machine and differences:
            # Not an error: the run continues correctly, it is only not bit-identical any more.
            logger.warning("resuming %s on another kind of machine (%s): training goes on, but its "
                           "results will not be bit-identical to an uninterrupted run on either",
                           self.out, "; ".join(differences))
        # Nothing is written before this returns (the run log opens after), so a damaged file
        # stops the resume with the run folder as it was.
        with reading_state(checkpoint / WEIGHTS_FILE):
            self.policy.core.load_state_dict(load_file(checkpoint / WEIGHTS_FILE))
        load_optimizer(self.optimizer, state_dir, self.device)
        with reading_state(state_dir / SCHEDULER_FILE):
            self.scheduler.load_state_dict(json.loads((state_dir / SCHEDULER_FILE).read_text()))
        self.stream.load_state_dict(state["sampler"])
        self.start_step = state["step"]
        rank_file = state_dir / f"rng_state_{self.accelerator.process_index}.json"
        with reading_state(rank_file):
            set_rng_state(json.loads(rank_file.read_text()), self.device)

    # The loop -------------------------------------------------------------------------------

    def run(self) -> TrainResult:
        from accelerate.utils import set_seed

        config, accelerator = self.config, self.accelerator
        started = time.perf_counter()
        set_seed(config.seed, device_specific=True)
        self._load_data()
        self._build_model()
        if accelerator.is_main_process:
            self.log = RunLog(self.out, config, self.start_step)

        window, totals = _Window(), _Window()
        last_train: dict[str, float] = {}
        last_val: dict[str, float] = {}
        checkpoint = self.resume_from
        batches = iter(self.loader)
        progress = _progress_bar(config, self.start_step, accelerator.is_main_process)
        try:
            for step in range(self.start_step + 1, config.steps + 1):
                terms, seconds, data_seconds = self._step(batches)
                window.add(terms, seconds, data_seconds, self.samples_per_step)
                totals.add({}, seconds, data_seconds, self.samples_per_step)
                progress.update(1)
                is_last = step == config.steps
                evaluate = self.val_set is not None and (
                    is_last or (config.eval_every > 0 and step % config.eval_every == 0)
                )
                if step % config.log_every == 0 or evaluate or is_last:
                    record = self._record(step, window)
                    last_train = {name: record[name] for name in terms}
                    if evaluate:
                        last_val = self._validate()
                        record.update(last_val)
                    if self.log is not None:
                        self.log.write(record)
                    progress.set_postfix(
                        loss=f"{record['loss']:.4f}", samples_s=f"{record['samples_per_s']:.1f}",
                        data=f"{record['data_time_fraction']:.0%}", refresh=False,
                    )
                    window = _Window()
                if step % config.save_every == 0 or is_last:
                    checkpoint = self._save(step)
        finally:
            progress.close()
            del batches  # stops the DataLoader workers
            if self.log is not None:
                self.log.close()
        if self.log is not None:
            plot_losses(self.out / TRAIN_LOG, self.out / LOSS_PLOT)
        return TrainResult(
            out=str(self.out),
            checkpoint=str(checkpoint),
            policy=config.policy,
            preset=config.preset,
            start_step=self.start_step,
            step=max(config.steps, self.start_step),
            train=last_train,
            val=last_val,
            samples_per_s=totals.samples_per_s,
            data_time_fraction=totals.data_time_fraction,
            seconds=time.perf_counter() - started,
            process_index=self.accelerator.process_index,
            step_in_backward=self.steps_in_backward,
            **self.params,
        )

    @property
    def samples_per_step(self) -> int:
        """Samples behind one optimizer step, over all processes and micro-batches."""
        c = self.config
        return c.batch_size * self.accelerator.num_processes * c.gradient_accumulation_steps

    def _step(self, batches: Iterator[dict]) -> tuple[dict[str, float], float, float]:
        """One optimizer step: its loss terms, wall time, and time spent waiting for data."""
        accelerator, accumulation = self.accelerator, self.config.gradient_accumulation_steps
        clip = self.config.grad_clip_norm
        started = time.perf_counter()
        data_seconds = 0.0
        terms: dict[str, float] = {}
        for _ in range(accumulation):
            fetch_started = time.perf_counter()
            batch = _to_device(next(batches), self.device)
            data_seconds += time.perf_counter() - fetch_started
            with accelerator.accumulate(self.model):
                loss, micro_terms = self.model(batch)
                accelerator.backward(loss)
                if accelerator.sync_gradients and clip is not None:
                    grad_norm = float(accelerator.clip_grad_norm_(self.model.parameters(), clip))
                # The accelerated optimizer steps (and zeroes) only on the last micro-batch.
                self.optimizer.step()
                self.optimizer.zero_grad(set_to_none=True)
            for name, value in micro_terms.items():
                terms[name] = terms.get(name, 0.0) + value / accumulation
        self.scheduler.step()
        if clip is not None:
            terms["grad_norm"] = grad_norm
        return terms, time.perf_counter() - started, data_seconds

    def _record(self, step: int, window: _Window) -> dict[str, Any]:
        """The train_log.jsonl record for ``step``: window means, averaged over processes."""
        names = sorted(window.sums)
        means = torch.tensor([window.sums[n] / window.steps for n in names], device=self.device)
        means = self.accelerator.reduce(means, "mean").tolist()
        groups = {g["name"]: g["lr"] for g in self.optimizer.param_groups}
        terms = dict(zip(names, means, strict=True))
        return {
            "step": step,
            "loss": terms.pop("loss"),
            **terms,
            "epoch": round(step * self.samples_per_step / len(self.train_set), 4),
            "lr": groups["main"],
            "backbone_lr": groups["backbone"],
            "samples_per_s": window.samples_per_s,
            "data_time_fraction": window.data_time_fraction,
            "step_time_s": window.seconds / window.steps,
        }

    def _validate(self) -> dict[str, float]:
        """Mean loss terms over the fixed val batches, prefixed "val_"; batches split over ranks."""
        accelerator = self.accelerator
        # The unwrapped module: a DDP forward would sync buffers, and ranks may see unequal
        # numbers of val batches. It keeps accelerate's autocast wrapper.
        policy = self.policy
        mine = self.val_indices[accelerator.process_index :: accelerator.num_processes]
        sums: dict[str, float] = {}
        cuda = [self.device] if self.device.type == "cuda" else []
        policy.eval()
        try:
            with torch.random.fork_rng(devices=cuda), torch.no_grad():
                torch.manual_seed(self.config.seed)
                for indices in mine:
                    samples = default_collate([self.val_set[i] for i in indices])
                    batch = _to_device(samples, self.device)
                    _, terms = policy(batch)
                    if self.policy_config.use_cvae:
                        # What inference sees: the action loss decoded from the prior mean.
                        _, prior = policy(batch, prior_latent=True)
                        terms[PRIOR_PREFIX + self.policy_config.action_loss] = (
                            prior[self.policy_config.action_loss])
                    for name, value in terms.items():
                        sums[name] = sums.get(name, 0.0) + value * len(indices)
        finally:
            policy.train()
        names = sorted(_loss_terms(self.policy_config, validation=True))
        count = sum(len(indices) for indices in mine)
        totals = torch.tensor([*(sums.get(n, 0.0) for n in names), count], device=self.device,
                              dtype=torch.float64)
        totals = accelerator.reduce(totals, "sum").tolist()
        return {f"val_{n}": totals[i] / totals[-1] for i, n in enumerate(names)}

    # Checkpoints ----------------------------------------------------------------------------

    def _save(self, step: int) -> Path:
        accelerator = self.accelerator
        name = step_name(step)
        final = self.checkpoints / name
        temp = self.checkpoints / f".{name}.tmp"
        state_dir = temp / TRAINING_STATE_DIR
        if accelerator.is_main_process:
            shutil.rmtree(temp, ignore_errors=True)
            state_dir.mkdir(parents=True)
        accelerator.wait_for_everyone()
        rank_file = state_dir / f"rng_state_{accelerator.process_index}.json"
        rank_file.write_text(json.dumps(rng_state(self.device)))
        if accelerator.is_main_process:
            self.policy.save_pretrained(temp)
            self.instruction_table.save(temp / INSTRUCTIONS_FILE)
            config_text = json.dumps(self.config.to_dict(), indent=2)
            (temp / TRAIN_CONFIG_FILE).write_text(config_text + "\n")
            dataset_text = json.dumps(dataclasses.asdict(self.dataset_info), indent=2)
            (temp / DATASET_FILE).write_text(dataset_text + "\n")
            save_optimizer(self.optimizer, state_dir)
            (state_dir / SCHEDULER_FILE).write_text(json.dumps(self.scheduler.state_dict()) + "\n")
            consumed = (step - self.start_step) * self.samples_per_step
            state = {
                "step": step,
                "sampler": self.stream.state_dict(consumed),
                "world_size": accelerator.num_processes,
                "split": self.split,
                "machine": arithmetic_fingerprint(self.device),
            }
            (state_dir / STATE_FILE).write_text(json.dumps(state, indent=2) + "\n")
        accelerator.wait_for_everyone()
        if accelerator.is_main_process:
            replace_dir(temp, final)
            point_last(self.checkpoints, name)
            if self.config.keep_last is not None:  # after `last` moved: it never points at a deleted one
                for old in sorted((p for p in self.checkpoints.iterdir() if p.name.isdigit()),
                                  key=lambda p: int(p.name))[:-self.config.keep_last]:
                    shutil.rmtree(old)
        accelerator.wait_for_everyone()
        return final


class _Window:
    """Sums over a run of steps: loss terms, wall time, time spent waiting for data, samples."""

    def __init__(self):
        self.sums: dict[str, float] = {}
        self.steps = 0
        self.seconds = 0.0
        self.data_seconds = 0.0
        self.samples = 0

    def add(self, terms: Mapping[str, float], seconds: float, data_seconds: float, samples: int):
        for name, value in terms.items():
            self.sums[name] = self.sums.get(name, 0.0) + value
        self.steps += 1
        self.seconds += seconds
        self.data_seconds += data_seconds
        self.samples += samples

    @property
    def samples_per_s(self) -> float:
        return self.samples / self.seconds if self.seconds else 0.0

    @property
    def data_time_fraction(self) -> float:
        return self.data_seconds / self.seconds if self.seconds else 0.0


def _loss_terms(config: PolicyConfig, validation: bool = False) -> set[str]:
    names = {"loss", config.action_loss}
    if config.use_cvae:
        names.add("kl")
        if validation:
            names.add(PRIOR_PREFIX + config.action_loss)
    if config.foresight:
        names.add("foresight")
    return names


def _val_batches(dataset: EpisodeDataset, config: TrainConfig) -> list[list[int]]:
    """Fixed val batches, evenly spaced over the val samples: every episode and phase counts."""
    count = min(config.val_batches * config.batch_size, len(dataset))
    indices = np.unique(np.linspace(0, len(dataset) - 1, count).round().astype(int)).tolist()
    return [indices[i : i + config.batch_size] for i in range(0, len(indices), config.batch_size)]


def _to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {key: value.to(device, non_blocking=True) for key, value in batch.items()}


def _progress_bar(config: TrainConfig, start_step: int, is_main: bool):
    from tqdm import tqdm

    # Only the main process draws one, and only on a terminal (logs get train_log.jsonl).
    return tqdm(total=config.steps, initial=start_step, desc=f"train {config.policy}",
                unit="step", dynamic_ncols=True, disable=None if is_main else True)
