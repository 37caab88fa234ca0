"""``foam imagine train``: fit the imagination model on (first frame, goal, instruction) pairs.

Output folder (the policy's layout): ``train_log.jsonl`` (denoiser steps), ``vae_log.jsonl``
(the small latent model's VAE phase), ``split.json`` (which pairs trained, which are held out
for ``foam imagine eval``), ``checkpoints/<step>/`` (``config.json``, the diffusers model
folders in safetensors, ``training_state/``) and ``checkpoints/last``.

Resume is exact: the denoiser's optimizer, the batch sampler's and the noise generator's
states are saved with each checkpoint, so N steps in one run and N/2 + N/2 give the same
weights. The VAE phase runs before step 0 and is checkpointed as step 0; a run interrupted
inside it starts the phase again (it is deterministic, so the result is the same).
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from foam.errors import InputFileError
from foam.goal.imagine.config import ImagineConfig
from foam.goal.imagine.model import Imaginer, build_imaginer, load_imaginer, to_pixels
from foam.goal.imagine.pairs import PairSet, load_pairs, split_pairs
from foam.train_io import (
    CHECKPOINTS_DIR,
    last_checkpoint,
    load_optimizer,
    point_last,
    reading_state,
    replace_dir,
    save_optimizer,
    step_name,
    truncate_log,
)

logger = logging.getLogger(__name__)

SPLIT_FILE = "split.json"
STATE_DIR = "training_state"
STATE_FILE = "state.json"
NOISE_RNG_FILE = "noise_rng.safetensors"


@dataclass(frozen=True)
class ImagineTrainResult:
    out: Path
    checkpoint: Path
    step: int
    start_step: int
    loss: float | None
    seconds: float
    vae_seconds: float
    train_pairs: int
    held_out_pairs: int

    def to_dict(self) -> dict:
        return {key: str(value) if isinstance(value, Path) else value
                for key, value in self.__dict__.items()}


def _split_record(data: Sequence[Path], pairs: PairSet, train: list[int], held: list[int]) -> dict:
    return {"data": [str(Path(d).resolve()) for d in data],
            "train": [pairs.names[i] for i in train], "held_out": [pairs.names[i] for i in held]}


def _save_checkpoint(out: Path, model: Imaginer, step: int, optimizer: torch.optim.Optimizer | None,
                     batches: np.random.Generator, noise: torch.Generator, split: dict) -> Path:
    from safetensors.torch import save_file

    checkpoints = out / CHECKPOINTS_DIR
    final = checkpoints / step_name(step)
    temp = checkpoints / f".{step_name(step)}.tmp"
    shutil.rmtree(temp, ignore_errors=True)
    (temp / STATE_DIR).mkdir(parents=True)
    model.save(temp)
    (temp / SPLIT_FILE).write_text(json.dumps(split, indent=1) + "\n")
    if optimizer is not None:
        save_optimizer(optimizer, temp / STATE_DIR)
    save_file({"state": noise.get_state()}, temp / STATE_DIR / NOISE_RNG_FILE)
    state = {"step": step, "batches": batches.bit_generator.state}
    (temp / STATE_DIR / STATE_FILE).write_text(json.dumps(state) + "\n")
    replace_dir(temp, final)
    point_last(checkpoints, final.name)
    return final


def autocast(config: ImagineConfig) -> contextlib.AbstractContextManager:
    if config.mixed_precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _train_vae(model: Imaginer, images: np.ndarray, out: Path, progress: bool) -> float:
    """The small latent model's autoencoder, on every training frame (first frames and goals)."""
    from tqdm import tqdm

    config = model.config
    started = time.perf_counter()
    optimizer = torch.optim.AdamW(model.vae.parameters(), lr=config.vae_lr)
    batches = np.random.default_rng([config.seed, 1])
    noise = torch.Generator().manual_seed(config.seed + 1)
    model.vae.train()
    with (out / "vae_log.jsonl").open("w") as log:
        for step in tqdm(range(1, config.vae_steps + 1), desc="imagine: VAE", disable=not progress):
            pixels = to_pixels(images[batches.integers(0, len(images), config.batch_size)])
            with autocast(config):
                loss, terms = model.vae_loss(pixels, noise)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if step % 10 == 0 or step == config.vae_steps:
                log.write(json.dumps({"step": step, "loss": loss.item(), **terms}) + "\n")
    model.vae.eval().requires_grad_(False)
    scale = model.set_latent_scale(images)
    logger.info("VAE: %d steps, latent scale %.3f", config.vae_steps, scale)
    return time.perf_counter() - started


def train_imagination(
    data: Sequence[str | Path],
    out: str | Path,
    steps: int,
    config: ImagineConfig | None = None,
    *,
    resume: bool = False,
    save_every: int = 500,
    log_every: int = 10,
    progress: bool = True,
) -> ImagineTrainResult:
    """Train (or, with ``resume``, continue to ``steps`` total denoiser steps) into ``out``."""
    from tqdm import tqdm

    out = Path(out)
    data = [Path(d) for d in data]
    if steps < 0:
        raise ValueError(f"--steps is {steps}; give a number >= 0")
    started = time.perf_counter()
    checkpoint = last_checkpoint(out) if resume else None
    if resume and checkpoint is None:
        raise FileNotFoundError(f"{out} has no checkpoints/last to resume; drop --resume to start a run")
    if not resume and (out / CHECKPOINTS_DIR).exists():
        raise FileExistsError(f"{out} already holds an imagination run; pass --resume or pick a new --out")

    if checkpoint is not None:
        model = load_imaginer(checkpoint)
        config = model.config
        with reading_state(checkpoint / STATE_DIR / STATE_FILE):
            state = json.loads((checkpoint / STATE_DIR / STATE_FILE).read_text())
        start_step = int(state["step"])
    else:
        config = config or ImagineConfig()
        start_step = 0

    pairs = load_pairs(data, config.image_size)
    train, held = split_pairs(pairs, config.holdout_fraction, config.seed)
    if not train:
        raise InputFileError(data[0], "gives no training pairs", "record more episodes or add a JSONL of pairs")
    split = _split_record(data, pairs, train, held)
    if checkpoint is not None:
        with reading_state(checkpoint / SPLIT_FILE):
            saved = json.loads((checkpoint / SPLIT_FILE).read_text())
        if saved["train"] != split["train"]:
            raise ValueError(f"--data gives other training pairs than the run in {out} was "
                             "trained on; resume with the same --data")
    out.mkdir(parents=True, exist_ok=True)
    (out / SPLIT_FILE).write_text(json.dumps(split, indent=1) + "\n")
    train_set = pairs.subset(train)

    batches = np.random.default_rng([config.seed, 2])
    noise = torch.Generator().manual_seed(config.seed + 2)
    vae_seconds = 0.0
    if checkpoint is None:
        model = build_imaginer(config, pairs.instructions)
        if getattr(model, "vae", None) is not None and config.pretrained is None:
            vae_seconds = _train_vae(model, np.concatenate([train_set.sources, train_set.targets]),
                                     out, progress)
        checkpoint = _save_checkpoint(out, model, 0, None, batches, noise, split)

    # Encoded once: the VAE and the text encoder are frozen from here on.
    sources = model.encode_images(train_set.sources)
    targets = model.encode_images(train_set.targets)
    text = model.encode_text(train_set.instructions)
    optimizer = torch.optim.AdamW(model.denoiser_parameters(), lr=config.lr)
    if start_step:
        if (checkpoint / STATE_DIR / "optimizer.json").exists():
            load_optimizer(optimizer, checkpoint / STATE_DIR, torch.device("cpu"))
        from safetensors.torch import load_file

        with reading_state(checkpoint / STATE_DIR / NOISE_RNG_FILE):
            noise.set_state(load_file(checkpoint / STATE_DIR / NOISE_RNG_FILE)["state"])
        batches.bit_generator.state = state["batches"]
    if start_step:
        truncate_log(out / "train_log.jsonl", start_step)

    model.unet.train()
    loss_value = None
    with (out / "train_log.jsonl").open("a") as log:
        bar = tqdm(range(start_step + 1, steps + 1), desc="imagine: denoiser", disable=not progress,
                   initial=start_step, total=steps)
        for step in bar:
            index = torch.from_numpy(batches.integers(0, len(train_set), config.batch_size))
            with autocast(config):
                loss = model.loss(sources[index], targets[index], text[index], noise)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            loss_value = loss.item()
            if step % log_every == 0 or step == steps:
                log.write(json.dumps({"step": step, "loss": loss_value}) + "\n")
                log.flush()
                bar.set_postfix(loss=f"{loss_value:.4f}")
            if step % save_every == 0 or step == steps:
                checkpoint = _save_checkpoint(out, model, step, optimizer, batches, noise, split)
    model.eval()
    return ImagineTrainResult(out=out, checkpoint=checkpoint, step=max(steps, start_step),
                              start_step=start_step, loss=loss_value,
                              seconds=time.perf_counter() - started, vae_seconds=vae_seconds,
                              train_pairs=len(train), held_out_pairs=len(held))
