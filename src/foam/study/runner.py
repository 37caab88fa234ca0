"""Run a study (record -> train -> evaluate -> report), resumably; report its status.

The study folder's layout: :mod:`foam.study.folder`.

Stages. Recording is skipped for episode files already there (each is renamed into place only
when whole). Then each policy in turn is trained and evaluated, so a run that is cut off
keeps every policy it finished. Training stops at the study's step count and resumes from
``checkpoints/last`` with the trainer's exact resume. With ``[select]``, every checkpoint
training kept is then evaluated on validation seeds and the best one (not the last) on the
test seeds. Each evaluation writes each finished rollout to ``episodes.partial.jsonl`` as it
comes; a rerun hands those to ``evaluate(done=...)``, which runs only the others, so the
merged results.json equals an uninterrupted run's (every rollout depends only on its task,
seed and settings). The report is rebuilt at the end of every run. A kill at any point (even
SIGKILL) loses at most the work since the last checkpoint or rollout. A folder may be moved or
copied: results and partial files name their checkpoint by its place in the folder
(``runs/<policy>/checkpoints/<step>``), so nothing reruns.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from foam.study.config import RUN_CONTROL, Study, load_study
from foam.study.folder import (
    DATA_DIR,
    PARTIAL_FILE,
    RUN_STATE_FILE,
    RUNS_DIR,
    SELECT_DIR,
    StudyError,
    Timings,
    adopt_study,
    kept_steps,
    lock,
    read_json,
    read_jsonl,
    saved_step,
    study_in,
    trained_step,
    write_json,
)
from foam.study.report import RESULTS_DIR, RESULTS_FILE, SELECTION_FILE, TIMINGS_FILE, TRAINING_FILE, Report, \
    write_report

__all__ = ["StudyRun", "choose_checkpoint", "rebuild_report", "run_study"]

# train_log.jsonl fields that measure the machine, not the training: kept out of training.json
# so a resumed study reports the same as an uninterrupted one (timings.json has the times).
_TIMING_FIELDS = ("samples_per_s", "data_time_fraction", "step_time_s")


@dataclass
class StudyRun:
    """What one ``run_study`` call did."""

    out: Path
    report: Report | None = None  # None until the run reaches the report
    done: list[str] = field(default_factory=list)  # stages that ran to completion in this call
    skipped: list[str] = field(default_factory=list)  # stages found complete
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [f"study in {self.out}: "
                 f"{len(self.done)} stage(s) run, {len(self.skipped)} already complete, "
                 f"{self.seconds / 60:.1f} min"]
        if self.report is not None:
            lines.append(self.report.summary())
        return "\n".join(lines)


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _select(study: Study, policies: Sequence[str] | None) -> list[str]:
    if not policies:
        return study.names
    unknown = [name for name in policies if name not in study.names]
    if unknown:
        raise StudyError(f"--policies {' '.join(unknown)}: not in the study; "
                         f"its policies are {', '.join(study.names)}")
    return [name for name in study.names if name in policies]  # the study's order


# --- stages -------------------------------------------------------------------------------------

def _record_stage(study: Study, out: Path, timings: Timings, run: StudyRun) -> None:
    from foam.data.record import episode_path
    from foam.sim.registry import select_tasks

    data = study.data
    tasks = [spec.name for spec in select_tasks(list(data.tasks))]
    total = len(tasks) * data.episodes
    there = sum(episode_path(out / DATA_DIR, task, index).exists()
                for task in tasks for index in range(data.episodes))
    if there == total:
        _say(f"[record] done: {total} episodes in {out / DATA_DIR}")
        run.skipped.append("record")
        return
    from foam.data.record import record

    _say(f"[record] {total - there} of {total} episodes ({data.episodes} per task of {len(tasks)} tasks "
         f"at {data.size[0]}x{data.size[1]}) into {out / DATA_DIR}")
    with timings.stage("record"):
        summary = record(tasks, data.episodes, out / DATA_DIR, seed=data.seed, image_size=data.size,
                         cameras=data.cameras, workers=study.workers, max_attempts=data.max_attempts)
    _say(f"[record] wrote {summary.written} episodes in {summary.seconds:.0f} s")
    run.done.append("record")


def _train_stage(study: Study, name: str, out: Path, timings: Timings, run: StudyRun,
                 instruction_table: Any) -> None:
    spec, budget = study.policy(name), study.train
    run_dir = out / RUNS_DIR / name
    step = trained_step(run_dir)
    summary_path = out / RESULTS_DIR / name / TRAINING_FILE
    if step is not None and step > budget.steps:
        raise StudyError(f"{run_dir} is at step {step}, past the study's {budget.steps} steps; "
                         "delete it to retrain, or raise train.steps in a new study folder")
    if step == budget.steps:
        _say(f"[train {name}] done: step {step} in {run_dir}")
        run.skipped.append(f"train {name}")
    else:
        from foam.train import TrainConfig, train

        if step is None and run_dir.exists():
            shutil.rmtree(run_dir)  # killed before its first checkpoint: nothing to resume
        _say(f"[train {name}] {spec.policy} ({spec.preset}) {budget.steps} steps x batch {budget.batch_size}"
             + (f", resuming at step {step}" if step else "") + f" into {run_dir}")
        config = TrainConfig(
            policy=spec.policy, data=str(out / DATA_DIR), out=str(run_dir), preset=spec.preset,
            steps=budget.steps, batch_size=budget.batch_size, log_every=budget.log_every,
            save_every=budget.save_every, eval_every=budget.eval_every, seed=budget.seed,
            split_seed=budget.split_seed,
            val_fraction=budget.val_fraction, num_workers=budget.num_workers,
            mixed_precision=budget.mixed_precision, resume=step is not None, keep_last=budget.keep_last,
            schedule=budget.schedule, warmup_steps=budget.warmup_steps, policy_overrides=spec.overrides)
        with timings.stage("train", name):
            train(config, instruction_table=instruction_table)
        timings.note_step_time(name, run_dir)
        run.done.append(f"train {name}")
    if step != budget.steps or not summary_path.is_file():
        write_json(summary_path, training_summary(run_dir, budget.steps, budget.batch_size))


def _drop_frame_cache_once_all_trained(study: Study, out: Path) -> None:
    if any(trained_step(out / RUNS_DIR / name) != study.train.steps for name in study.names):
        return
    from foam.data.episode import frame_cache_files

    files = frame_cache_files(out / DATA_DIR)
    if files:
        size = sum(f.stat().st_size for f in files)
        for f in files:
            f.unlink()
        _say(f"[drop cache] every policy is trained: deleted training's frame cache ({size / 1e9:.1f} GB)")


def training_summary(run_dir: Path, steps: int, batch_size: int) -> dict[str, Any]:
    """training.json: the log without its timing fields, the last terms, and how flat the end is.

    ``last_tenth_change`` is the mean loss over the last tenth of the logged steps relative to
    the tenth before it (-0.01: still falling 1% per tenth of the run).
    """
    log = [{k: v for k, v in r.items() if k not in _TIMING_FIELDS} for r in read_jsonl(run_dir / "train_log.jsonl")]
    log = [r for r in log if r.get("step", steps + 1) <= steps]
    final = {k: v for k, v in log[-1].items() if k not in ("step", "epoch") and not k.startswith("val_")} if log else {}
    with_val = [r for r in log if "val_loss" in r]
    val = {k: v for k, v in with_val[-1].items() if k.startswith("val_")} if with_val else {}
    tenth = len(log) // 10
    change = None
    if tenth >= 1:
        last = sum(r["loss"] for r in log[-tenth:]) / tenth
        before = sum(r["loss"] for r in log[-2 * tenth:-tenth]) / tenth
        change = (last - before) / before if before else None
    return {"steps": steps, "batch_size": batch_size, "final": final, "val": val,
            "last_tenth_change": change, "log": log}


@dataclass(frozen=True)
class _Rollouts:
    """One resumable evaluation of a checkpoint: the test evaluation or one selection candidate."""

    stage: str  # "eval" or "select": timings.json's section
    name: str  # "foam", "foam 006000": its entry there
    checkpoint: Path
    tasks: list[str]
    trials: int
    seed: int
    videos: int
    res_dir: Path

    @property
    def label(self) -> str:
        return f"{self.stage} {self.name}"


def _checkpoint_place(checkpoint: Any) -> list[Any]:
    """Which checkpoint of the study folder a recorded path names, wherever the folder is now:
    ``runs/<policy>/checkpoints/<step>``, a copied ``last`` folder read as its step. Comparing
    absolute paths made every evaluation run again after the folder was moved or copied."""
    path = Path(str(checkpoint))
    step = int(path.name) if path.name.isdigit() else saved_step(path)
    return [*path.parts[-4:-1], path.name if step is None else step]


def _same_header(recorded: Any, header: Mapping[str, Any]) -> bool:
    if not isinstance(recorded, dict) or recorded.keys() != header.keys():
        return False
    return ({**recorded, "checkpoint": _checkpoint_place(recorded["checkpoint"])}
            == {**header, "checkpoint": _checkpoint_place(header["checkpoint"])})


def _eval_fingerprint(study: Study, job: _Rollouts) -> dict[str, Any]:
    """What the partial file's header must equal for its rollouts to be kept, as JSON reads
    it back (tuples become lists: compared unconverted, no header ever matched)."""
    settings = {k: v for k, v in study.to_dict()["eval"].items() if k not in RUN_CONTROL}
    return json.loads(json.dumps({**settings, "checkpoint": str(job.checkpoint), "tasks": job.tasks,
                                  "trials": job.trials, "seed": job.seed}))


def _results_match(job: _Rollouts, study: Study) -> bool:
    try:
        config = json.loads((job.res_dir / RESULTS_FILE).read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    return ("checkpoint" in config
            and _checkpoint_place(config["checkpoint"]) == _checkpoint_place(job.checkpoint)
            and config.get("tasks") == job.tasks and config.get("trials") == job.trials
            and config.get("seed") == job.seed
            and config.get("max_steps") == study.eval.max_steps)


def _rollouts(study: Study, job: _Rollouts, timings: Timings, run: StudyRun) -> None:
    """Evaluate ``job`` into its folder, or finish an interrupted evaluation of it."""
    res_dir = job.res_dir
    if _results_match(job, study):
        (res_dir / PARTIAL_FILE).unlink(missing_ok=True)  # a kill between results.json and its removal
        _say(f"[{job.label}] done: {res_dir / RESULTS_FILE}")
        run.skipped.append(job.label)
        return
    from tqdm import tqdm

    from foam.evaluate import evaluate

    e = study.eval
    partial = res_dir / PARTIAL_FILE
    header = _eval_fingerprint(study, job)
    lines = read_jsonl(partial)
    done = [line["record"] for line in lines[1:] if "record" in line]
    if lines and not _same_header(lines[0].get("header"), header):
        _say(f"[{job.label}] {partial} is from other settings: starting the evaluation over")
        done = []
    # Rewritten whole, so a line torn by a kill never runs into the next record.
    res_dir.mkdir(parents=True, exist_ok=True)
    temp = partial.with_name(f".{partial.name}.tmp")
    temp.write_text("".join(json.dumps(line) + "\n" for line in
                            [{"header": header}, *({"record": r} for r in done)]), encoding="utf-8")
    os.replace(temp, partial)
    total = len(job.tasks) * job.trials
    _say(f"[{job.label}] {total - len(done)} of {total} rollouts ({job.trials} per task of {len(job.tasks)} "
         f"tasks) into {res_dir}")
    with timings.stage(job.stage, job.name), partial.open("a", encoding="utf-8") as log, \
            tqdm(total=total, initial=len(done), desc=job.label, unit="ep", file=sys.stderr,
                 disable=None) as bar:
        def keep(record: Mapping[str, Any]) -> None:
            log.write(json.dumps({"record": record, "t": time.time()}) + "\n")
            log.flush()
            os.fsync(log.fileno())
            bar.update(1)

        evaluate(job.checkpoint, job.tasks, job.trials, res_dir, goal=e.goal, goal_source=e.goal_source,
                 agg_range=e.agg_range, agg_lambda=e.agg_lambda, query_every=e.query_every, seed=job.seed,
                 workers=study.workers, videos=job.videos, max_steps=e.max_steps, render_size=e.render_size,
                 progress=keep, done=done)
    partial.unlink()
    run.done.append(job.label)


def _candidates(study: Study, run_dir: Path) -> list[Path]:
    """The step checkpoints a finished training run kept, oldest first."""
    folders = [run_dir / "checkpoints" / f"{step:06d}" for step in kept_steps(study.train)]
    missing = [f for f in folders if not (f / "config.json").is_file()]
    if missing:
        raise StudyError(f"{missing[0]} is missing, and checkpoint selection compares it; delete "
                         f"{run_dir} to retrain, or set [select] trials = 0 in a new study folder")
    return folders


def choose_checkpoint(candidates: Sequence[Mapping[str, Any]]) -> Mapping[str, Any]:
    """The candidate with the most validation successes; ties go to the later step."""
    if not candidates:
        raise StudyError("no checkpoint to choose from; train the policy first")
    return max(candidates, key=lambda c: (c["successes"], c["step"]))


def _select_stage(study: Study, name: str, out: Path, timings: Timings, run: StudyRun) -> Path:
    """Evaluate every kept checkpoint on the validation seeds; the chosen one's folder."""
    from foam.sim.registry import select_tasks

    s = study.select
    tasks = [spec.name for spec in select_tasks(list(s.tasks))]
    res_dir = out / RESULTS_DIR / name
    rows = []
    for checkpoint in _candidates(study, out / RUNS_DIR / name):
        job = _Rollouts("select", f"{name} {checkpoint.name}", checkpoint, tasks, s.trials, s.seed, 0,
                        res_dir / SELECT_DIR / checkpoint.name)
        _rollouts(study, job, timings, run)
        overall = json.loads((job.res_dir / RESULTS_FILE).read_text())["overall"]["all"]
        rows.append({"step": int(checkpoint.name), "checkpoint": str(checkpoint),
                     "successes": overall["successes"], "rollouts": overall["trials"]})
    chosen = choose_checkpoint(rows)
    write_json(res_dir / SELECTION_FILE, {
        "rule": "most successes on the validation seeds; ties go to the later step",
        "tasks": tasks, "trials": s.trials, "seed": s.seed, "candidates": rows, "chosen": chosen["step"]})
    _say(f"[select {name}] step {chosen['step']}: " + ", ".join(
        f"{r['step']} {r['successes']}/{r['rollouts']}" for r in rows))
    return Path(chosen["checkpoint"])


def _eval_stage(study: Study, name: str, out: Path, timings: Timings, run: StudyRun,
                checkpoint: Path | None = None) -> None:
    from foam.evaluate import resolve_checkpoint
    from foam.sim.registry import select_tasks

    e = study.eval
    tasks = [spec.name for spec in select_tasks(list(e.tasks))]
    checkpoint = checkpoint or resolve_checkpoint(out / RUNS_DIR / name)
    _rollouts(study, _Rollouts("eval", name, checkpoint, tasks, e.trials, e.seed, e.videos,
                               out / RESULTS_DIR / name), timings, run)


# --- entry points ---------------------------------------------------------------------------------

def run_study(study_path: str | Path, out: str | Path, policies: Sequence[str] | None = None, *,
              record_only: bool = False, drop_cache: bool = False, instruction_table: Any = None) -> StudyRun:
    """Run (or finish) the study of ``study_path`` in folder ``out``; see the module docstring.

    ``policies`` limits training and evaluation to those names (recording and the report
    always cover the study); ``record_only`` records the episodes and stops (to train later,
    or elsewhere); ``drop_cache`` deletes training's frame cache (as large as the data) once
    every policy of the study is trained; ``instruction_table`` is handed to ``train`` (tests pass a fixed one
    instead of MiniLM's embeddings).
    """
    started = time.perf_counter()
    study_path = Path(study_path)
    study = load_study(study_path)
    names = [] if record_only else _select(study, policies)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = StudyRun(out=out)
    with lock(out):
        adopt_study(study_path, study, out)
        timings = Timings(out)
        state = {"pid": os.getpid(), "started": time.time(), "policies": names, "finished": False}

        def stage(label: str) -> None:
            write_json(out / RUN_STATE_FILE, {**state, "stage": label, "stage_started": time.time()})

        stage("record")
        _record_stage(study, out, timings, run)
        for name in names:
            stage(f"train {name}")
            _train_stage(study, name, out, timings, run, instruction_table)
            if drop_cache:
                _drop_frame_cache_once_all_trained(study, out)
            chosen = None
            if study.select.trials:
                stage(f"select {name}")
                chosen = _select_stage(study, name, out, timings, run)
            stage(f"eval {name}")
            _eval_stage(study, name, out, timings, run, chosen)
        stage("report")
        run.report = write_report(out, study, dict(timings.data))
        state["finished"] = True
        stage("finished")
    run.seconds = time.perf_counter() - started
    return run


def rebuild_report(out: str | Path) -> Report:
    """Rebuild report.json/md/png from the study folder alone (its study.toml and results), or a
    pooled or combined report from the study folders its report.json names."""
    from foam.study.derived import rebuild_derived

    out = Path(out)
    derived = rebuild_derived(out)
    if derived is not None:
        return derived
    study = study_in(out)
    timings = {}
    if (out / TIMINGS_FILE).is_file():
        timings = read_json(out / TIMINGS_FILE, "delete it (it only holds wall times) and rebuild")
    return write_report(out, study, timings)
