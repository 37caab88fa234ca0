"""The files of a training run: checkpoint folders and their training state, the ``last``
pointer, train_log.jsonl, TensorBoard events and the loss plot (layout in ``foam.train``).

``foam.train`` owns the loop; this module owns what it writes and what a resume reads back.
Nothing is pickled. Every read goes through :func:`reading_state`, so a damaged file stops a
resume with one line naming it (``foam.errors``).
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from foam.errors import RESUME_FIX, InputFileError, reading

if TYPE_CHECKING:
    from foam.train_config import TrainConfig

TRAIN_LOG = "train_log.jsonl"
TENSORBOARD_DIR = "tb"
LOSS_PLOT = "loss.png"
CHECKPOINTS_DIR = "checkpoints"
LAST = "last"
INSTRUCTIONS_FILE = "instructions.safetensors"
TRAIN_CONFIG_FILE = "train_config.json"
DATASET_FILE = "dataset.json"  # DatasetInfo: evaluation renders at the recorded image size
TRAINING_STATE_DIR = "training_state"
STATE_FILE = "state.json"
OPTIMIZER_TENSORS = "optimizer.safetensors"
OPTIMIZER_FILE = "optimizer.json"
SCHEDULER_FILE = "scheduler.json"


# --------------------------------------------------------------------------------------------
# Checkpoint files


@contextlib.contextmanager
def reading_state(path: Path) -> Iterator[None]:
    """:func:`foam.errors.reading` with the resume fix, also over readers that name their own."""
    try:
        with reading(path, RESUME_FIX):
            yield
    except InputFileError as error:
        if error.fix == RESUME_FIX:
            raise
        raise InputFileError(error.path, error.problem, RESUME_FIX) from error


def last_checkpoint(out: Path) -> Path | None:
    """The checkpoint ``out/checkpoints/last`` points to; None when there is no ``last``."""
    last = out / CHECKPOINTS_DIR / LAST
    if last.is_dir():  # the link
        return last.resolve()
    if last.is_file():  # where links were refused
        with reading_state(last):
            return out / CHECKPOINTS_DIR / last.read_text().strip()
    return None


def step_name(step: int) -> str:
    return f"{step:06d}"  # LeRobot's naming: folders sort by step


def replace_dir(temp: Path, final: Path) -> None:
    """Move ``temp`` to ``final``; a leftover ``final`` (a crash before ``last`` moved) goes."""
    if final.exists():
        stale = final.with_name(f".{final.name}.stale")
        shutil.rmtree(stale, ignore_errors=True)
        os.replace(final, stale)
        os.replace(temp, final)
        shutil.rmtree(stale)
    else:
        os.replace(temp, final)


def point_last(checkpoints: Path, name: str) -> None:
    temp = checkpoints / f".{LAST}.tmp"
    temp.unlink(missing_ok=True)
    try:
        temp.symlink_to(name, target_is_directory=True)
    except OSError:
        temp.write_text(name + "\n")
    last = checkpoints / LAST
    if last.is_dir() and not last.is_symlink():
        # A copied run whose copy followed the link: "last" is a duplicate of its step folder,
        # and a link cannot replace a directory.
        shutil.rmtree(last)
    os.replace(temp, last)


def save_optimizer(optimizer: torch.optim.Optimizer, directory: Path) -> None:
    """Moment tensors to safetensors, parameter groups (and any scalar state) to JSON."""
    state = optimizer.state_dict()
    tensors, scalars = {}, {}
    for index, values in state["state"].items():
        for key, value in values.items():
            if torch.is_tensor(value):
                tensors[f"{index}.{key}"] = value.detach().contiguous().cpu()
            else:
                scalars[f"{index}.{key}"] = value
    save_file(tensors, directory / OPTIMIZER_TENSORS)
    text = json.dumps({"param_groups": state["param_groups"], "scalars": scalars}, indent=2)
    (directory / OPTIMIZER_FILE).write_text(text + "\n")


def load_optimizer(
    optimizer: torch.optim.Optimizer, directory: Path, device: torch.device
) -> None:
    with reading_state(directory / OPTIMIZER_FILE):
        saved = json.loads((directory / OPTIMIZER_FILE).read_text())
        scalars, saved_groups = dict(saved["scalars"]), list(saved["param_groups"])
    state: dict[int, dict[str, Any]] = {}
    # safetensors names CPUs "cpu" only; accelerate's multi-process CPU device is "cpu:0".
    where = "cpu" if device.type == "cpu" else str(device)
    with reading_state(directory / OPTIMIZER_TENSORS):
        flat = {**load_file(directory / OPTIMIZER_TENSORS, device=where), **scalars}
        for name, value in flat.items():
            index, key = name.split(".", 1)
            state.setdefault(int(index), {})[key] = value
        # JSON turned tuples (AdamW's betas) into lists; "params" stays a list.
        groups = [{k: tuple(v) if isinstance(v, list) and k != "params" else v
                   for k, v in g.items()} for g in saved_groups]
        optimizer.load_state_dict({"state": state, "param_groups": groups})


def rng_state(device: torch.device) -> dict[str, Any]:
    version, internal, gauss = random.getstate()
    kind, keys, position, has_gauss, cached = np.random.get_state()
    state = {
        "python": [version, list(internal), gauss],
        "numpy": [kind, keys.tolist(), int(position), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state().tolist(),
    }
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device).tolist()
    return state


def set_rng_state(state: Mapping[str, Any], device: torch.device) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, position, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.array(keys, dtype=np.uint32), position, has_gauss, cached))
    torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(torch.tensor(state["cuda"], dtype=torch.uint8), device)


# --------------------------------------------------------------------------------------------
# Logs and plots


class RunLog:
    """train_log.jsonl, TensorBoard and (optionally) W&B; the main process only."""

    def __init__(self, out: Path, config: TrainConfig, start_step: int):
        from torch.utils.tensorboard import SummaryWriter

        out.mkdir(parents=True, exist_ok=True)
        self.path = out / TRAIN_LOG
        if start_step:
            truncate_log(self.path, start_step)
        self.file = self.path.open("a")
        # purge_step drops events a crashed run logged after the checkpoint resumed from.
        self.tensorboard = SummaryWriter(str(out / TENSORBOARD_DIR),
                                         purge_step=start_step + 1 if start_step else None)
        self.wandb = None
        if config.wandb:
            try:
                import wandb
            except ImportError as error:
                raise ImportError("--wandb needs Weights & Biases: pip install wandb") from error
            self.wandb = wandb.init(project="foam", name=out.name, dir=str(out),
                                    config=config.to_dict())

    def write(self, record: Mapping[str, Any]) -> None:
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        step = record["step"]
        for key, value in record.items():
            if key in ("step", "epoch"):
                continue
            if key.startswith("val_"):
                tag = f"val/{key[4:]}"
            elif key in ("lr", "backbone_lr", "samples_per_s", "data_time_fraction", "step_time_s"):
                tag = f"perf/{key}"
            else:
                tag = f"train/{key}"
            self.tensorboard.add_scalar(tag, value, step)
        if self.wandb is not None:
            self.wandb.log(dict(record), step=step)

    def close(self) -> None:
        self.file.close()
        self.tensorboard.close()
        if self.wandb is not None:
            self.wandb.finish()


def truncate_log(path: Path, step: int) -> None:
    """Drop records after ``step``: a crashed run may have logged past its last checkpoint."""
    if not path.exists():
        return
    kept = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # half a line: the crash came mid-write
            continue
        if isinstance(record, dict) and record.get("step", step + 1) <= step:
            kept.append(line)
    temp = path.with_name(f".{path.name}.tmp")
    temp.write_text("".join(line + "\n" for line in kept))
    os.replace(temp, path)


def read_log(path: str | Path) -> list[dict[str, Any]]:
    """The records of a train_log.jsonl."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def plot_losses(log_path: str | Path, png_path: str | Path) -> Path:
    """One panel per loss term (train line, val markers) from a train_log.jsonl, as a PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    records = read_log(log_path)
    perf = {"step", "epoch", "lr", "backbone_lr", "samples_per_s", "data_time_fraction",
            "step_time_s", "grad_norm"}
    terms = ["loss"] + sorted({k for r in records for k in r
                               if k not in perf and not k.startswith("val_") and k != "loss"})
    figure = Figure(figsize=(4 * len(terms), 3.2), layout="constrained")
    FigureCanvasAgg(figure)
    for axes, term in zip(figure.subplots(1, len(terms), squeeze=False)[0], terms, strict=True):
        for prefix, style in (("", {"linewidth": 1}), ("val_", {"marker": "o", "markersize": 3})):
            points = [(r["step"], r[prefix + term]) for r in records if prefix + term in r]
            if points:
                axes.plot(*zip(*points), label="val" if prefix else "train", **style)
        values = [r[p + term] for r in records for p in ("", "val_") if p + term in r]
        if values and min(values) > 0:
            axes.set_yscale("log")
        axes.set_title(term)
        axes.set_xlabel("step")
        axes.grid(alpha=0.3)
        axes.legend()
    png_path = Path(png_path)
    temp = png_path.with_name(f".{png_path.name}.tmp.png")
    figure.savefig(temp, dpi=100)
    os.replace(temp, png_path)
    return png_path

