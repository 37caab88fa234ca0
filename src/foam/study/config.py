"""The study file: one TOML that declares a whole experiment, read into frozen dataclasses.

Layout (``studies/smoke.toml`` is the smallest complete example)::

    [study]   name (default: the file's name), reference (the policy every other one is
              compared with), workers, extends (a parent study file, relative to this one:
              its tables with this file's keys over them; a [policies] table here replaces
              the parent's whole)
    [data]    tasks (selectors as ``foam record``), episodes per task, size [H, W], cameras,
              seed, max_attempts
    [train]   preset, steps, batch_size (the budget every policy gets), seed, split_seed
              (the train/val split's alone; default: seed), log_every, save_every,
              eval_every, val_fraction, num_workers, keep_last, mixed_precision,
              schedule ("constant" or "cosine" decay to 0 at steps), warmup_steps,
              set = {KEY = VALUE} (``foam train --set`` overrides for every policy)
    [eval]    tasks (default: the data's), trials, goal, goal_source, seed, query_every,
              max_steps, render_size, agg_range, agg_lambda, videos
    [select]  trials (0, the default: evaluate the last checkpoint), tasks (default: the
              data's), seed: which kept checkpoint to evaluate, chosen on validation rollouts
              from initial states the evaluation never uses
    [policies.NAME]   policy (default NAME), preset (default the train preset), set = {...}
                      (merged over [train].set)

Steps and batch size live only in ``[train]``, so every policy trains on the same budget. Every
problem is one :class:`~foam.errors.InputFileError` naming the file, the key and the fix.
Kept light: no torch; the task registry is imported only to check selectors.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from foam.errors import InputFileError
from foam.policy.config import POLICIES, PRESETS, PolicyConfig, PolicyFeatures

__all__ = ["DataSpec", "EvalSpec", "PolicySpec", "SelectSpec", "Study", "TrainSpec", "extends_document",
           "load_study", "parse_study", "study_document"]

GOALS = ("oracle", "none", "recorded", "generated")
EXTENDS = "extends"  # [study] extends = "PARENT.toml"
MIXED_PRECISIONS = ("no", "bf16")
# Settings that change no result: a rerun may change them without starting over.
RUN_CONTROL = frozenset({"workers", "num_workers", "videos"})
# foam.train_config.SCHEDULES, repeated so that reading a study does not import torch (a test
# asserts they agree).
SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class DataSpec:
    """What ``foam record`` records: ``episodes`` per task of ``tasks`` at ``size``."""

    tasks: tuple[str, ...]
    episodes: int
    size: tuple[int, int]
    cameras: tuple[str, ...] = ("head",)
    seed: int = 0
    max_attempts: int = 10


@dataclass(frozen=True)
class TrainSpec:
    """The training budget and settings shared by every policy (``TrainConfig`` fields)."""

    preset: str
    steps: int
    batch_size: int
    seed: int = 0
    split_seed: int | None = None  # None: seed
    log_every: int = 10
    save_every: int = 1000
    eval_every: int = 1000
    val_fraction: float = 0.1
    num_workers: int = 1
    keep_last: int = 1
    mixed_precision: str = "no"
    schedule: str = "constant"
    warmup_steps: int = 0
    overrides: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class EvalSpec:
    """How every policy is evaluated (``evaluate`` arguments); the same seeds for all."""

    tasks: tuple[str, ...]
    trials: int
    goal: str = "oracle"
    goal_source: str | None = None
    seed: int = 0
    query_every: int | None = None  # None: each checkpoint's own (its preset's)
    max_steps: int = 450
    render_size: tuple[int, int] | None = None  # None: the recorded size
    agg_range: int = 100
    agg_lambda: float = 0.01
    videos: int = 0


@dataclass(frozen=True)
class SelectSpec:
    """Checkpoint selection on validation initial states; off when ``trials`` is 0.

    Every checkpoint training kept (``train.keep_last`` of them, ``train.save_every`` apart)
    runs ``trials`` rollouts per task of ``tasks`` from seeds ``seed + i``, disjoint from the
    evaluation's, and the one with the most successes (ties: the later step) is evaluated. So
    a policy whose success churns once its loss is flat is not reported at whichever step the
    budget happened to end on, and the test seeds play no part in the choice.
    """

    trials: int = 0
    tasks: tuple[str, ...] = ()  # empty: the data's tasks (the seen ones)
    seed: int = 1_000_000


@dataclass(frozen=True)
class PolicySpec:
    """One row of the table: ``name`` is the label, ``policy`` which of the five it is."""

    name: str
    policy: str
    preset: str
    overrides: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Study:
    """A whole experiment; ``to_dict`` is what a rerun compares against the first run's."""

    name: str
    reference: str
    workers: int
    data: DataSpec
    train: TrainSpec
    eval: EvalSpec
    policies: tuple[PolicySpec, ...]
    select: SelectSpec = SelectSpec()

    def policy(self, name: str) -> PolicySpec:
        for spec in self.policies:
            if spec.name == name:
                return spec
        raise KeyError(name)

    @property
    def names(self) -> list[str]:
        return [spec.name for spec in self.policies]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def differences(self, other: Study) -> list[str]:
        """Settings of ``other`` (an earlier run of the same folder) that change results here.

        Run-control settings may differ, and policies may be added or dropped; a policy both
        declare must be the same.
        """
        return [f"{key} = {theirs!r} (now {mine!r})" for key, mine, theirs in self.changed(other)]

    def changed(self, other: Study, ignore: frozenset[str] = frozenset()) -> list[tuple[str, Any, Any]]:
        """``(key, value here, value in other)`` for each result-changing setting that differs,
        keys as ``section.key`` or ``policies.NAME``; keys in ``ignore`` are left out."""
        mine, theirs = self.to_dict(), other.to_dict()
        found = []
        for section in ("data", "train", "eval", "select"):
            for key, value in mine[section].items():
                name = f"{section}.{key}"
                if key not in RUN_CONTROL and name not in ignore and theirs[section].get(key) != value:
                    found.append((name, value, theirs[section].get(key)))
        old = {p["name"]: p for p in theirs["policies"]}
        for spec in mine["policies"]:
            if spec["name"] in old and old[spec["name"]] != spec:
                found.append((f"policies.{spec['name']}", spec, old[spec["name"]]))
        return found


# --- reading ---------------------------------------------------------------------------------

class _Table:
    """One TOML table: typed getters that name ``prefix.key`` in every error, and a check
    that no key was left unread (a typo must not silently fall back to a default)."""

    def __init__(self, path: Path, prefix: str, values: Any):
        self.path, self.prefix = path, prefix
        if not isinstance(values, Mapping):
            self.fail("", f"must be a table, got {values!r}", f"write it as [{prefix}]")
        self.values = dict(values)
        self.used: set[str] = set()

    def fail(self, key: str, problem: str, fix: str):
        where = ".".join(part for part in (self.prefix, key) if part)
        raise InputFileError(self.path, f"{where} {problem}", fix)

    def get(self, key: str, default: Any = dataclasses.MISSING) -> Any:
        self.used.add(key)
        if key in self.values:
            return self.values[key]
        if default is dataclasses.MISSING:
            typo = difflib.get_close_matches(key, list(self.values), n=1)
            if typo:  # "stepz = 4" is a typo of the key, better named than a missing "steps"
                self.fail(typo[0], "is not a known key", f"did you mean {key}?")
            self.fail(key, "is missing", f"add {key} = ... under [{self.prefix}]")
        return default

    def integer(self, key: str, default: Any = dataclasses.MISSING, minimum: int = 0) -> Any:
        value = self.get(key, default)
        if value is None and default is None:
            return None
        if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
            self.fail(key, f"= {value!r} is invalid", f"set it to an integer >= {minimum}")
        return value

    def number(self, key: str, default: Any, low: float, high: float) -> float:
        value = self.get(key, default)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not low <= value < high:
            self.fail(key, f"= {value!r} is invalid", f"set it to a number in [{low}, {high})")
        return float(value)

    def choice(self, key: str, default: Any, allowed: tuple[str, ...]) -> str:
        value = self.get(key, default)
        if value not in allowed:
            self.fail(key, f"= {value!r} is invalid", f"choose one of {', '.join(allowed)}")
        return value

    def strings(self, key: str, default: Any = dataclasses.MISSING) -> tuple[str, ...]:
        value = self.get(key, default)
        if isinstance(value, str):
            value = [value]
        if (not isinstance(value, (list, tuple)) or not value
                or not all(isinstance(v, str) and v for v in value)):
            self.fail(key, f"= {value!r} is invalid", 'give a list of names, e.g. ["pick_blocks"]')
        return tuple(value)

    def size(self, key: str, default: Any = dataclasses.MISSING) -> Any:
        value = self.get(key, default)
        if value is None and default is None:
            return None
        if isinstance(value, str):  # "240x320", as the CLI writes it
            try:
                value = [int(v) for v in value.lower().split("x")]
            except ValueError:
                value = None
        if (not isinstance(value, (list, tuple)) or len(value) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)):
            self.fail(key, f"= {value!r} is invalid", "give [H, W] in pixels, e.g. [240, 320]")
        return (int(value[0]), int(value[1]))

    def finish(self, known: tuple[str, ...] = ()) -> None:
        for key in self.values:
            if key not in self.used and key not in known:
                close = difflib.get_close_matches(key, sorted(self.used | set(known)), n=1)
                hint = f"did you mean {close[0]}?" if close else (
                    f"known keys: {', '.join(sorted(self.used | set(known)))}")
                self.fail(key, "is not a known key", hint)


def _overrides(table: _Table, key: str) -> dict[str, Any]:
    """``set = {"features.crop" = [...], image_shift = 4}`` -> TrainConfig.policy_overrides.

    Dotted keys and a nested ``features`` table both reach PolicyFeatures fields, as
    ``foam train --set features.X=...`` does.
    """
    raw = table.get(key, {})
    if not isinstance(raw, Mapping):
        table.fail(key, f"= {raw!r} is invalid", 'write it as set = {image_shift = 4, "features.crop" = [...]}')
    policy_fields = {f.name for f in dataclasses.fields(PolicyConfig)} - {"policy", "features"}
    feature_fields = {f.name for f in dataclasses.fields(PolicyFeatures)}
    result: dict[str, Any] = {}
    for name, value in raw.items():
        *parents, leaf = name.split(".")
        if parents == [] and leaf == "features" and isinstance(value, Mapping):
            items = [(f"features.{k}", v) for k, v in value.items()]
        else:
            items = [(name, value)]
        for dotted, item in items:
            *parents, leaf = dotted.split(".")
            if parents == ["features"] and leaf in feature_fields:
                result.setdefault("features", {})[leaf] = item
            elif not parents and leaf in policy_fields:
                result[leaf] = item
            else:
                known = sorted(policy_fields | {f"features.{f}" for f in feature_fields})
                close = difflib.get_close_matches(dotted, known, n=1)
                table.fail(f"{key}.{dotted}", "is not a PolicyConfig field",
                           f"did you mean {close[0]}?" if close else f"known fields: {', '.join(known)}")
    return result


def _merge(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    merged = {**base, **extra}
    if "features" in base or "features" in extra:
        merged["features"] = {**base.get("features", {}), **extra.get("features", {})}
    return merged


def _check_policy(table: _Table, spec: PolicySpec) -> None:
    """Build the policy's config now, so a bad override fails before hours of recording."""
    base = PolicyConfig.preset(spec.policy, spec.preset)
    overrides = dict(spec.overrides)
    try:
        features = dataclasses.replace(base.features, **overrides.pop("features", {}))
        dataclasses.replace(base, features=features, **overrides)
    except (ValueError, TypeError) as error:
        table.fail("set", f"gives an invalid policy config ({error})",
                   f"fix the override under [policies.{spec.name}] or [train]")


def _check_tasks(table: _Table, key: str, selectors: tuple[str, ...]) -> tuple[str, ...]:
    from foam.sim.registry import select_tasks

    try:
        return tuple(spec.name for spec in select_tasks(list(selectors)))
    except (KeyError, ValueError) as error:
        message = error.args[0] if error.args else str(error)
        table.fail(key, f"names an unknown task ({message})",
                   "use task, scenario or category names as `foam tasks` lists them")


def parse_study(path: str | Path, document: Mapping[str, Any]) -> Study:
    """A :class:`Study` from a parsed TOML document; errors name ``path`` and the key."""
    path = Path(path)
    root = _Table(path, "", document)
    sections = {name: _Table(path, name, root.get(name, {}))
                for name in ("study", "data", "train", "eval", "select")}
    policies_raw = root.get("policies", {})
    root.finish()

    meta = sections["study"]
    name = meta.get("name", path.stem)
    if not isinstance(name, str) or not name:
        meta.fail("name", f"= {name!r} is invalid", "give the study a non-empty name")
    workers = meta.integer("workers", 1, minimum=1)
    reference = meta.get("reference", "foam")

    d = sections["data"]
    data = DataSpec(tasks=d.strings("tasks"), episodes=d.integer("episodes", minimum=1),
                    size=d.size("size"), cameras=d.strings("cameras", ("head",)),
                    seed=d.integer("seed", 0), max_attempts=d.integer("max_attempts", 10, minimum=1))
    _check_tasks(d, "tasks", data.tasks)

    t = sections["train"]
    train = TrainSpec(
        preset=t.choice("preset", "cpu", PRESETS), steps=t.integer("steps", minimum=1),
        batch_size=t.integer("batch_size", minimum=1), seed=t.integer("seed", 0),
        split_seed=t.integer("split_seed", None),
        log_every=t.integer("log_every", 10, minimum=1), save_every=t.integer("save_every", 1000, minimum=1),
        eval_every=t.integer("eval_every", 1000), val_fraction=t.number("val_fraction", 0.1, 0.0, 1.0),
        num_workers=t.integer("num_workers", 1), keep_last=t.integer("keep_last", 1, minimum=1),
        mixed_precision=t.choice("mixed_precision", "no", MIXED_PRECISIONS),
        schedule=t.choice("schedule", "constant", SCHEDULES), warmup_steps=t.integer("warmup_steps", 0, minimum=0),
        overrides=_overrides(t, "set"))

    e = sections["eval"]
    evaluation = EvalSpec(
        tasks=e.strings("tasks", data.tasks), trials=e.integer("trials", minimum=1),
        goal=e.choice("goal", "oracle", GOALS), goal_source=e.get("goal_source", None),
        seed=e.integer("seed", 0), query_every=e.integer("query_every", None, minimum=1),
        max_steps=e.integer("max_steps", 450, minimum=1), render_size=e.size("render_size", None),
        agg_range=e.integer("agg_range", 100, minimum=1), agg_lambda=e.number("agg_lambda", 0.01, 0.0, 1e9),
        videos=e.integer("videos", 0))
    if evaluation.goal_source is not None and not isinstance(evaluation.goal_source, str):
        e.fail("goal_source", f"= {evaluation.goal_source!r} is invalid", "give a path as a string")
    _check_tasks(e, "tasks", evaluation.tasks)

    c = sections["select"]
    selection = SelectSpec(trials=c.integer("trials", 0), tasks=c.strings("tasks", data.tasks),
                           seed=c.integer("seed", SelectSpec.seed))
    if selection.trials:
        _check_tasks(c, "tasks", selection.tasks)
        if train.keep_last < 2:
            c.fail("trials", f"= {selection.trials} has one checkpoint to choose from (train.keep_last = "
                   f"{train.keep_last})", "raise train.keep_last to the number of checkpoints to compare")
        validation = range(selection.seed, selection.seed + selection.trials)
        test = range(evaluation.seed, evaluation.seed + evaluation.trials)
        if validation.start < test.stop and test.start < validation.stop:
            c.fail("seed", f"= {selection.seed} runs seeds {validation.start}..{validation.stop - 1}, "
                   f"which the evaluation uses too ({test.start}..{test.stop - 1})",
                   f"choose a seed of at least {test.stop}")

    if not isinstance(policies_raw, Mapping) or not policies_raw:
        root.fail("policies", "declares no policy", "add a table per policy, e.g. [policies.foam]")
    policies = []
    for label, raw in policies_raw.items():
        p = _Table(path, f"policies.{label}", raw)
        # A table named after one of the five needs no policy key; a variant ("foam_q10") does.
        kind = p.choice("policy", label if label in POLICIES else dataclasses.MISSING, POLICIES)
        spec = PolicySpec(name=label, policy=kind, preset=p.choice("preset", train.preset, PRESETS),
                          overrides=_merge(train.overrides, _overrides(p, "set")))
        p.finish()
        _check_policy(p, spec)
        policies.append(spec)
    labels = [spec.name for spec in policies]
    if reference not in labels:
        meta.fail("reference", f"= {reference!r} is not one of the policies ({', '.join(labels)})",
                  "name the [policies.X] table the others are compared with")
    for table in sections.values():
        table.finish()
    return Study(name=name, reference=reference, workers=workers, data=data, train=train,
                 eval=evaluation, policies=tuple(policies), select=selection)


def load_study(path: str | Path) -> Study:
    """Read and check a study file; one InputFileError naming the file and key on any problem."""
    path = Path(path)
    return parse_study(path, study_document(path))


def study_document(path: str | Path) -> dict[str, Any]:
    """The study file's TOML document with its ``[study] extends`` chain merged in (see
    :func:`extends_document`); a file that extends nothing is returned as written."""
    return _resolve_extends(Path(path), ())


def extends_document(parent: Mapping[str, Any], child: Mapping[str, Any]) -> dict[str, Any]:
    """``child`` over ``parent``: tables merge key by key (a key the child gives replaces the
    parent's), except ``[policies]``, which the child replaces whole when it declares any, so a
    study can drop policies as well as add them. ``extends`` itself is not kept."""
    merged = _deep_merge(parent, {key: value for key, value in child.items() if key != "policies"})
    if "policies" in child:
        merged["policies"] = child["policies"]
    if isinstance(merged.get("study"), Mapping):
        merged["study"] = {key: value for key, value in merged["study"].items() if key != EXTENDS}
    return merged


def _deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in over.items():
        both_tables = isinstance(value, Mapping) and isinstance(base.get(key), Mapping)
        merged[key] = _deep_merge(base[key], value) if both_tables else value
    return merged


def _read_toml(path: Path, referrer: Path | None) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        if referrer is not None:
            raise InputFileError(referrer, f"study.extends names {path}, which is missing",
                                 "give the parent study's path relative to this file") from None
        raise InputFileError(path, "is missing", "give the path of a study file, e.g. studies/smoke.toml") from None
    except (OSError, UnicodeDecodeError) as error:
        raise InputFileError(path, f"cannot be read ({error})", "check the file") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise InputFileError(path, f"is not valid TOML ({error})",
                             "fix the syntax at that line (see https://toml.io)") from None


def _resolve_extends(path: Path, chain: tuple[Path, ...]) -> dict[str, Any]:
    document = _read_toml(path, chain[-1] if chain else None)
    meta = document.get("study", {})
    if not isinstance(meta, Mapping) or EXTENDS not in meta:
        return document
    parent_name = meta[EXTENDS]
    if not isinstance(parent_name, str) or not parent_name:
        raise InputFileError(path, f"study.extends = {parent_name!r} is invalid",
                             "give the parent study's path relative to this file, e.g. \"cpu_goal.toml\"")
    parent_path = (path.parent / parent_name).resolve()
    here = chain + (path.resolve(),)
    if parent_path in here:
        raise InputFileError(path, f"study.extends = {parent_name!r} closes a loop "
                             f"({' -> '.join(p.name for p in (*here, parent_path))})",
                             "let one study in the chain extend none")
    merged = extends_document(_resolve_extends(parent_path, here), document)
    # The name defaults to this file's, not the parent's: a budget check must not report as its parent.
    merged["study"] = {**merged["study"], "name": meta.get("name", path.stem)}
    return merged
