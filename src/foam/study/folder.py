"""A study folder's files, read and written without torch (``foam study status`` reads them
from another shell while a run works).

The study folder ``DIR``::

    DIR/study.toml                 the study file, copied at the first run (with the studies
                                   it extends merged in, so the folder needs no other file);
                                   later runs must agree
    DIR/data/                      the recorded episodes (``foam record``)
    DIR/runs/<policy>/             each policy's training folder (``foam train --out``)
    DIR/results/<policy>/          its evaluation (``foam eval --out``: results.json, .md, .png,
                                   videos/) and training.json (the training log, summarised)
    DIR/results/<policy>/episodes.partial.jsonl
                                   finished rollouts of an evaluation that was interrupted
    DIR/results/<policy>/select/<step>/, selection.json
                                   with [select]: each kept checkpoint's validation rollouts,
                                   and which checkpoint was evaluated
    DIR/timings.json               wall time of each stage, summed over runs; the machine;
                                   each policy's median training step (host load shows there)
    DIR/run.json                   what the latest run is doing (read by ``foam study status``)
    DIR/report.json, report.md, report.png

One run at a time per folder: ``DIR/.lock`` is held with ``flock`` while a run works (the
kernel releases it when the process dies, so a killed run never blocks the next).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import statistics
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import tomli_w

from foam.errors import reading
from foam.files import process_temp_path
from foam.machine import describe as machine_description
from foam.study.config import EXTENDS, Study, TrainSpec, load_study, study_document
from foam.study.report import STUDY_FILE, TIMINGS_FILE

__all__ = ["DATA_DIR", "LOCK_FILE", "PARTIAL_FILE", "RUNS_DIR", "RUN_STATE_FILE", "SELECT_DIR", "StudyError",
           "Timings", "adopt_study", "kept_steps", "lock", "lock_held", "read_json", "read_jsonl", "run_state",
           "saved_step", "study_in", "trained_step", "write_json"]

DATA_DIR, RUNS_DIR = "data", "runs"
PARTIAL_FILE = "episodes.partial.jsonl"
SELECT_DIR = "select"  # results/<policy>/select/<step>/: each candidate's validation rollouts
RUN_STATE_FILE = "run.json"
LOCK_FILE = ".lock"


class StudyError(ValueError):
    """A study folder that cannot be run as asked: one line naming the problem and the fix."""


# --- small files ------------------------------------------------------------------------------

def write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    temp = process_temp_path(path)
    temp.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")
    os.replace(temp, path)


def read_json(path: Path, fix: str) -> Any:
    with reading(path, fix):
        return json.loads(path.read_text(encoding="utf-8"))


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    """The whole lines of a JSON-lines file; a line torn by a kill is dropped."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines(keepends=True):
        if not line.endswith("\n"):
            break  # the writer was killed mid-line
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict):
            records.append(record)
    return records


class Timings:
    """timings.json: seconds per stage, summed over runs (an interrupted run's part counts)."""

    def __init__(self, out: Path):
        self.path = out / TIMINGS_FILE
        self.data: dict[str, Any] = {}
        if self.path.is_file():
            with contextlib.suppress(OSError, ValueError):
                self.data = json.loads(self.path.read_text())
        self.data.setdefault("train", {})
        self.data.setdefault("eval", {})

    @contextlib.contextmanager
    def stage(self, stage: str, name: str | None = None) -> Iterator[None]:
        started = time.perf_counter()
        try:
            yield
        finally:
            seconds = time.perf_counter() - started
            if name is None:
                self.data[stage] = self.data.get(stage, 0.0) + seconds
            else:
                named = self.data.setdefault(stage, {})
                named[name] = named.get(name, 0.0) + seconds
            # A study run one policy per call may span machines: each stage keeps its own.
            machine = machine_description()
            self.data["machine"] = machine
            self.data.setdefault("machines", {})[stage if name is None else f"{stage} {name}"] = machine
            write_json(self.path, self.data)

    def note_step_time(self, name: str, run_dir: Path) -> None:
        """The median training step of ``name``'s whole log: wall times of one configuration on
        the same CPU model still vary between sessions (host load), and the step time shows it."""
        times = [r["step_time_s"] for r in read_jsonl(run_dir / "train_log.jsonl") if "step_time_s" in r]
        if times:
            self.data.setdefault("train_step_s", {})[name] = statistics.median(times)
            write_json(self.path, self.data)


@contextlib.contextmanager
def lock(out: Path) -> Iterator[None]:
    handle = (out / LOCK_FILE).open("a+")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            state = run_state(out)
            raise StudyError(f"{out} is in use by another `foam study run` (pid {state.get('pid', '?')}); "
                             "wait for it (`foam study status DIR`) or stop it first") from None
        yield
    finally:
        handle.close()  # releases the lock


def lock_held(out: Path) -> bool:
    path = out / LOCK_FILE
    if not path.exists():
        return False
    with path.open("a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(handle, fcntl.LOCK_UN)
        return False


def run_state(out: Path) -> dict[str, Any]:
    path = out / RUN_STATE_FILE
    with contextlib.suppress(OSError, ValueError):
        return dict(json.loads(path.read_text()))
    return {}


# --- the folder's study file --------------------------------------------------------------------

def adopt_study(study_path: Path, study: Study, out: Path) -> None:
    """Copy the study file into ``out``, or check it agrees with the one a first run copied."""
    copy = out / STUDY_FILE
    text = _self_contained_text(study_path)
    if copy.exists():
        if copy.resolve() == study_path.resolve():
            return
        earlier = load_study(copy)
        differences = study.differences(earlier)
        if differences:
            raise StudyError(f"{out} was started from another study ({'; '.join(differences)}); "
                             f"run the study in {copy} again, or choose another --out")
        if copy.read_text(encoding="utf-8") == text:
            return
    temp = copy.with_name(f".{copy.name}.tmp")
    temp.write_text(text, encoding="utf-8")
    os.replace(temp, copy)


def _self_contained_text(study_path: Path) -> str:
    """The study file as written, or, when it extends another, its merged document: a folder's
    copy must rebuild its report without the studies/ tree it came from."""
    text = study_path.read_text(encoding="utf-8")
    if EXTENDS not in tomllib.loads(text).get("study", {}):
        return text
    return (f"# {study_path.name} with the studies it extends merged in, written by `foam study run`;\n"
            f"# edit {study_path.name}, not this copy.\n\n" + tomli_w.dumps(study_document(study_path)))


def study_in(out: Path) -> Study:
    if not (out / STUDY_FILE).is_file():
        raise StudyError(f"{out} is not a study folder (it has no {STUDY_FILE}); "
                         "give the folder a `foam study run ... --out DIR` wrote")
    return load_study(out / STUDY_FILE)


# --- checkpoints --------------------------------------------------------------------------------

def saved_step(checkpoint: Path) -> int | None:
    """The step a checkpoint folder's training state records, None when it cannot be read."""
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        return int(json.loads((checkpoint / "training_state" / "state.json").read_text())["step"])
    return None


def trained_step(run_dir: Path) -> int | None:
    """The step of ``run_dir/checkpoints/last``, None when there is none."""
    last = run_dir / "checkpoints" / "last"
    if last.is_symlink():
        name = Path(os.readlink(last)).name
    elif last.is_dir():
        # A copy that followed the link (cp -r, shutil.copytree): the checkpoint's own state has
        # the step. Reading the name "last" as no step made the stage delete the run and retrain.
        return saved_step(last)
    elif last.is_file():
        name = last.read_text().strip()
    else:
        return None
    return int(name) if name.isdigit() else None


def kept_steps(train: TrainSpec) -> list[int]:
    """The checkpoint steps a finished training run keeps (every save_every, the last step,
    the newest keep_last of them): the candidates of checkpoint selection."""
    saved = sorted({*range(train.save_every, train.steps + 1, train.save_every), train.steps})
    return saved[-train.keep_last:]
