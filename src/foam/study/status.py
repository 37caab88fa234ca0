"""``foam study status``: what a study folder has done, what runs, and an ETA, from its
files alone (no torch, no lock taken), so it can watch a run from another shell."""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from foam.data.episode import CACHE_DIRNAME, frame_cache_files
from foam.study.derived import derived_report, derived_status, format_derived_status
from foam.study.report import RESULTS_DIR, RESULTS_FILE, SELECTION_FILE, TIMINGS_FILE, TRAINING_FILE
from foam.study.folder import (
    DATA_DIR,
    PARTIAL_FILE,
    RUNS_DIR,
    SELECT_DIR,
    Timings,
    kept_steps,
    lock_held,
    read_jsonl,
    run_state,
    study_in,
    trained_step,
)

__all__ = ["format_status", "study_status"]


def _trained_to(training_file: Path) -> int:
    """The last step a results/<policy>/training.json logged (0 when there is none)."""
    try:
        summary = json.loads(training_file.read_text(encoding="utf-8"))
        return min(int(summary["steps"]), max((int(r["step"]) for r in summary["log"]), default=0))
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def _rollouts_done(folder: Path, total: int) -> tuple[int, list[float]]:
    """How many of an evaluation's ``total`` rollouts in ``folder`` finished, and when (the
    partial file's stamps; none once results.json is whole)."""
    if (folder / RESULTS_FILE).is_file() and not (folder / PARTIAL_FILE).exists():
        return total, []
    lines = [line for line in read_jsonl(folder / PARTIAL_FILE) if "record" in line]
    return len(lines), [line["t"] for line in lines if "t" in line]


def _bytes_under(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) if folder.is_dir() else 0


def _disk_use(out: Path) -> dict[str, int]:
    """Bytes the folder holds, by what holds them. The resized frames training reads are as
    large as the data and are the part a user may delete: training rebuilds them in minutes
    (imagined goals, also in the cache folder, cost far more to redo: they count as data)."""
    data = out / DATA_DIR
    frames = sum(f.stat().st_size for f in frame_cache_files(data))
    return {"data": _bytes_under(data) - frames, "frame_cache": frames,
            "runs": _bytes_under(out / RUNS_DIR), "free": shutil.disk_usage(out).free}


def _rate_from_stamps(stamps: list[float]) -> float | None:
    """Seconds per item from the times items finished, None with fewer than two."""
    stamps = sorted(stamps)
    return (stamps[-1] - stamps[0]) / (len(stamps) - 1) if len(stamps) >= 2 else None


def study_status(out: str | Path) -> dict[str, Any]:
    """What is done, what runs, and an ETA, from the folder's files alone (no torch)."""
    from foam.data.record import episode_path
    from foam.sim.registry import select_tasks

    out = Path(out)
    derived = derived_report(out)
    if derived is not None:
        return derived_status(derived)
    study = study_in(out)
    running = lock_held(out)
    state = run_state(out)
    timings = Timings(out).data if (out / TIMINGS_FILE).is_file() else {"train": {}, "eval": {}}
    if running:
        overall = "running"
    elif state.get("finished"):
        overall = "finished"
    elif state:
        overall = "interrupted"
    else:
        overall = "not started"
    current = state.get("stage") if running else None

    stages: list[dict[str, Any]] = []
    files = [episode_path(out / DATA_DIR, t.name, i) for t in select_tasks(list(study.data.tasks))
             for i in range(study.data.episodes)]
    there = [f for f in files if f.exists()]
    per_file = _rate_from_stamps([f.stat().st_mtime for f in there][-20:])
    stages.append({"stage": "record", "done": len(there), "total": len(files), "unit": "episodes",
                   "eta_s": 0.0 if len(there) == len(files) else
                   (None if per_file is None else per_file * (len(files) - len(there)))})

    eval_tasks = select_tasks(list(study.eval.tasks))
    rollouts = len(eval_tasks) * study.eval.trials
    select = study.select
    candidates = kept_steps(study.train) if select.trials else []
    per_candidate = len(select_tasks(list(select.tasks))) * select.trials
    select_rollouts = per_candidate * len(candidates)
    step_times, rollout_times = {}, {}
    progress = {}
    trained_elsewhere = set()
    for spec in study.policies:
        run_dir = out / RUNS_DIR / spec.name
        log = read_jsonl(run_dir / "train_log.jsonl")
        step = trained_step(run_dir) or 0
        if not step and _trained_to(out / RESULTS_DIR / spec.name / TRAINING_FILE) >= study.train.steps:
            # A folder of committed results: training.json says the run finished, elsewhere.
            step = study.train.steps
            trained_elsewhere.add(spec.name)
        logged = max([r.get("step", 0) for r in log], default=0)
        times = [r["step_time_s"] for r in log[-5:] if "step_time_s" in r]
        if times:
            step_times[spec.name] = sum(times) / len(times)
        res = out / RESULTS_DIR / spec.name
        evaluated, stamps = _rollouts_done(res, rollouts)
        seconds = timings.get("eval", {}).get(spec.name)
        rate = seconds / rollouts if evaluated == rollouts and seconds else _rate_from_stamps(stamps)
        if rate is not None:
            rollout_times[spec.name] = rate
        selected = sum(_rollouts_done(res / SELECT_DIR / f"{candidate:06d}", per_candidate)[0]
                       for candidate in candidates)
        if (res / SELECTION_FILE).is_file():  # committed without its candidates' results
            selected = select_rollouts
        progress[spec.name] = (step, logged, evaluated, selected)

    def mean(values: Mapping[str, float]) -> float | None:
        return sum(values.values()) / len(values) if values else None

    steps = study.train.steps
    for spec in study.policies:
        step, logged, evaluated, selected = progress[spec.name]
        per_step = step_times.get(spec.name, mean(step_times))
        shown = max(step, logged) if current == f"train {spec.name}" else step
        stages.append({"stage": f"train {spec.name}", "policy": spec.name, "done": shown, "total": steps,
                       "unit": "steps",
                       "eta_s": 0.0 if step >= steps else (None if per_step is None else per_step * (steps - shown))})
        per_rollout = rollout_times.get(spec.name, mean(rollout_times))
        if select.trials:
            stages.append({"stage": f"select {spec.name}", "policy": spec.name, "done": selected,
                           "total": select_rollouts, "unit": "rollouts", "eta_s": 0.0 if selected >= select_rollouts else
                           (None if per_rollout is None else per_rollout * (select_rollouts - selected))})
        stages.append({"stage": f"eval {spec.name}", "policy": spec.name, "done": evaluated, "total": rollouts,
                       "unit": "rollouts",
                       "eta_s": 0.0 if evaluated >= rollouts else
                       (None if per_rollout is None else per_rollout * (rollouts - evaluated))})
    notes = {f"train {name}": "trained elsewhere: no run folder here" for name in trained_elsewhere}
    if not there and trained_elsewhere:
        notes["record"] = "recorded elsewhere: no data here"
    # A run of `--policies foam` will not reach the other policies: they are not its ETA.
    in_run = set(state.get("policies") or []) if running else None
    for entry in stages:
        if entry["stage"] in notes:
            entry.update(state="done", eta_s=0.0, note=notes[entry["stage"]])
        elif entry["done"] >= entry["total"]:
            entry["state"] = "done"
        elif in_run is not None and "policy" in entry and entry["policy"] not in in_run:
            entry.update(state="not in this run", eta_s=None)
        else:
            entry["state"] = ("running" if entry["stage"] == current else
                              "interrupted" if entry["done"] else "waiting")
    left = [s for s in stages if s["state"] not in ("done", "not in this run")]
    if overall == "not started" and any(s["state"] == "done" for s in stages if s["stage"].startswith("eval ")):
        overall = "results only"  # no run started here: a folder of committed results (docs/results/study_*)
    known = [s["eta_s"] for s in left if s["eta_s"] is not None]
    report = out / "report.json"
    return {
        "dir": str(out), "study": study.name, "state": overall, "pid": state.get("pid") if running else None,
        "stage": current, "stages": stages,
        "report": str(report) if report.is_file() else None,
        "eta_s": sum(known) if len(known) == len(left) else None,
        "eta_known_s": sum(known), "stages_without_estimate": [s["stage"] for s in left if s["eta_s"] is None],
        "timings": timings, "disk": _disk_use(out),
    }


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _gb(size: int) -> str:
    return f"{size / 1e9:.1f} GB" if size >= 1e8 else f"{size / 1e6:.1f} MB"


def format_status(status: Mapping[str, Any]) -> str:
    """The lines ``foam study status`` prints."""
    if "derived" in status:
        return format_derived_status(status)
    head = f"study {status['study']} in {status['dir']}: {status['state']}"
    if status["pid"]:
        head += f" (pid {status['pid']}, {status['stage']})"
    lines = [head]
    width = max(len(s["stage"]) for s in status["stages"])
    for s in status["stages"]:
        eta = "" if s["state"] in ("done", "not in this run") else (
            ", ETA unknown" if s["eta_s"] is None else f", ~{_duration(s['eta_s'])} left")
        note = f" ({s['note']})" if s.get("note") else ""
        lines.append(f"  {s['stage']:<{width}}  {s['done']:>5}/{s['total']:<5} {s['unit']:<8}  {s['state']}{eta}{note}")
    lines.append(f"  report: {status['report'] or 'not written yet'}")
    disk = status["disk"]
    line = f"  disk: data {_gb(disk['data'])}, runs {_gb(disk['runs'])}, {_gb(disk['free'])} free"
    if disk["frame_cache"]:
        trained = all(s["state"] == "done" for s in status["stages"] if s["stage"].startswith("train "))
        folder = Path(status["dir"]) / DATA_DIR / CACHE_DIRNAME
        line += (f"; training's frame cache {_gb(disk['frame_cache'])} ({folder}/frames-*.npy, goals-*.npy: "
                 + ("every policy is trained, delete them to free the room)" if trained
                    else "rebuilt when a policy trains; delete them once every policy is trained, "
                         "or run with --drop-cache)"))
    lines.append(line)
    if not status["stages_without_estimate"]:
        lines.append("ETA: done" if status["eta_s"] == 0 else f"ETA: {_duration(status['eta_s'])} for what is left")
    else:
        lines.append(f"ETA: at least {_duration(status['eta_known_s'])}; no estimate yet for "
                     f"{', '.join(status['stages_without_estimate'])} (one finished step or rollout gives one)")
    return "\n".join(lines)

