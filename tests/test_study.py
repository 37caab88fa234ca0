"""foam study: the smoke study end to end, a run killed mid-train and mid-eval (SIGKILL) and
rerun gives the same report, the exact McNemar test, study-file errors, --keep-last."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from foam import cli
from foam.data.episode import frame_cache_files
from foam.policy import language
from foam.study import StudyError, format_status, load_study, rebuild_report, run_study, study_status
from foam.study import config as foam_study_config
from foam.study.paired import mcnemar_exact, paired_counts, pooled

torch.set_num_threads(1)

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "studies" / "smoke.toml"
POLICIES = ("foam", "mt_act")

# Stands in for MiniLM (seconds to load, in every process): a fixed unit vector per string.
# The subprocess below defines the same class from this source, so both embed alike.
ENCODER_SOURCE = '''
class FakeEncoder:
    def encode(self, texts, **options):
        import hashlib
        import numpy as np
        rows = []
        for text in texts:
            seed = int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")
            vector = np.random.default_rng(seed).normal(size=384).astype(np.float32)
            rows.append(vector / np.linalg.norm(vector))
        return np.stack(rows)
'''
exec(ENCODER_SOURCE)  # defines FakeEncoder here too

# Runs `foam study run` in a fresh process and SIGKILLs it at a chosen point: the Nth
# optimizer step of training or the Nth rollout of evaluation. No finally block, flush or
# atexit runs, as when the machine cuts a run off.
KILLER = ENCODER_SOURCE + textwrap.dedent('''
    import os, signal, sys
    import torch
    torch.set_num_threads(1)
    import foam.policy.language as language
    language._load_model = FakeEncoder
    where, count = sys.argv[1], int(sys.argv[2])
    if where == "train":
        import foam.train as module
        owner, name = module._Run, "_step"
    else:
        import foam.rollout as module
        owner, name = module.Roller, "run"
    original, calls = getattr(owner, name), [0]
    def killing(self, *args):
        calls[0] += 1
        if calls[0] == count:
            os.kill(os.getpid(), signal.SIGKILL)
        return original(self, *args)
    setattr(owner, name, killing)
    from foam.cli import main
    sys.exit(main(sys.argv[3:]))
''')


@pytest.fixture(scope="module")
def fake_language():
    saved = dict(language._memory_cache)  # real embeddings other tests cached in this process
    language._memory_cache.clear()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(language, "_load_model", FakeEncoder)
        yield
    language._memory_cache.clear()
    language._memory_cache.update(saved)


@pytest.fixture(scope="module")
def smoke(fake_language, tmp_path_factory) -> Path:
    """The committed smoke study, run once without interruption through the CLI."""
    out = tmp_path_factory.mktemp("smoke") / "study"
    assert cli.main(["study", "run", str(SMOKE), "--out", str(out)]) == 0
    return out


def _report(out: Path) -> tuple[dict, str]:
    """report.json and report.md without their wall times (the one part that may differ)."""
    report = json.loads((out / "report.json").read_text())
    report.pop("timings")
    markdown = (out / "report.md").read_text().split("## Wall time")[0].rstrip()
    return report, markdown


def _results(out: Path, policy: str) -> dict:
    results = json.loads((out / "results" / policy / "results.json").read_text())
    results["config"].pop("checkpoint")  # the path of this folder's checkpoint
    return results


def _weights(out: Path, policy: str) -> bytes:
    return (out / "runs" / policy / "checkpoints" / "last" / "model.safetensors").read_bytes()


# --- the smoke study end to end ---------------------------------------------------------------

def test_smoke_study_writes_the_report_with_tables_pairs_and_plot(smoke):
    report, markdown = _report(smoke)
    assert report["not_evaluated"] == []
    for policy in POLICIES:
        entry = report["policies"][policy]
        assert entry["evaluated"] and entry["step"] == 4
        assert entry["tasks"]["open_top_drawer"]["trials"] == 2
        assert entry["categories"]["cabinet"]["tasks"] == 1
        assert entry["training"]["steps"] == 4 and "loss" in entry["training"]["final"]
    comparison = report["paired"]["baselines"]["mt_act"]
    pair = comparison["tasks"]["open_top_drawer"]
    assert pair["pairs"] == 2 and pair["unpaired"] == 0
    assert pair["both"] + pair["reference_only"] + pair["baseline_only"] + pair["neither"] == 2
    assert pair["p_value"] == mcnemar_exact(pair["reference_only"], pair["baseline_only"])
    assert comparison["pooled"]["seen"]["pairs"] == 2 and "unseen" not in comparison["pooled"]
    assert "McNemar" in report["paired"]["test"]
    claims = {(c["first"], c["second"], c["group"]): c["verdict"] for c in report["claims"]}
    assert claims[("foam", "mt_act", "unseen")] == "not measured"  # no unseen task in the smoke
    assert claims[("foam", "baku", "seen")] == "not measured"  # no BAKU either
    assert claims[("foam", "mt_act", "seen")] != "not measured"
    # Table I header and one row per policy, the per-task and paired tables.
    assert "| policy | dual_arm | block | cabinet | locker | others | seen avg | unseen |" in markdown
    assert "\n| foam | — | — | " in markdown and "\n| mt_act | — | — | " in markdown
    assert "| open_top_drawer | cabinet |" in markdown and "| mt_act | pooled seen | 2 |" in markdown
    assert "## Wall time" in (smoke / "report.md").read_text()
    assert (smoke / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    timings = json.loads((smoke / "timings.json").read_text())
    assert set(timings["train"]) == set(timings["eval"]) == set(POLICIES) and timings["record"] > 0
    assert set(timings["machines"]) == {"record", *(f"{s} {p}" for s in ("train", "eval") for p in POLICIES)}
    assert set(timings["train_step_s"]) == set(POLICIES) and all(t > 0 for t in timings["train_step_s"].values())


def test_wall_times_name_each_machine_when_the_stages_ran_on_several():
    from foam.study.report import _timings_text

    one = {"record": 60.0, "train": {"foam": 120.0}, "eval": {"foam": 30.0}, "machine": "A",
           "machines": {"record": "A", "train foam": "A", "eval foam": "A"}}
    assert _timings_text(one).endswith("eval foam 0.5 min. Machine: A.")
    two = {**one, "train": {"foam": 120.0, "baku": 240.0}, "eval": {"foam": 30.0, "baku": 60.0},
           "machines": {**one["machines"], "train baku": "B", "eval baku": "B"}}
    assert _timings_text(two).endswith("Machines: A (record, train foam, eval foam); B (train baku, eval baku).")
    # The median step shows a slower session on the same CPU model, which the wall times alone hide.
    stepped = {**one, "train_step_s": {"foam": 0.334}}
    assert _timings_text(stepped).endswith("eval foam 0.5 min. Median training step: foam 0.33 s. Machine: A.")


def test_the_study_trains_with_its_learning_rate_schedule(smoke, tmp_path):
    from foam.train_config import SCHEDULES

    assert SCHEDULES == foam_study_config.SCHEDULES  # the study's light copy of the trainer's
    study = tmp_path / "cosine.toml"
    study.write_text(SMOKE.read_text().replace("steps = 4\n", 'steps = 4\nschedule = "cosine"\nwarmup_steps = 2\n', 1))
    assert (load_study(study).train.schedule, load_study(study).train.warmup_steps) == ("cosine", 2)
    out = tmp_path / "out"
    out.mkdir()
    shutil.copytree(smoke / "data", out / "data")
    run_study(study, out, policies=["foam"])
    logs = ((folder / "runs" / "foam" / "train_log.jsonl").read_text() for folder in (out, smoke))
    rates, constant = ([json.loads(line)["lr"] for line in log.splitlines()] for log in logs)
    # Each record holds the rate the next step uses: the warm-up reaches the peak (the smoke
    # study's constant rate) at step 2, then the cosine halves it by step 3 and ends at 0 (a
    # warm-up of 1 step would log 7.5e-5 at step 2).
    peak = constant[0]
    assert constant == [peak] * 4 and rates == pytest.approx([peak, peak, peak / 2, 0.0])


def test_the_study_trains_with_its_split_seed(smoke, tmp_path, monkeypatch):
    import foam.train

    study = tmp_path / "split.toml"
    study.write_text(SMOKE.read_text().replace("steps = 4\n", "steps = 4\nseed = 1\nsplit_seed = 0\n", 1))
    assert (load_study(study).train.seed, load_study(study).train.split_seed) == (1, 0)
    assert load_study(SMOKE).train.split_seed is None
    out = tmp_path / "out"
    out.mkdir()
    shutil.copytree(smoke / "data", out / "data")
    configs = []

    class Stop(Exception):
        pass

    def stop(config, **_):
        configs.append(config)
        raise Stop

    monkeypatch.setattr(foam.train, "train", stop)
    with pytest.raises(Stop):
        run_study(study, out, policies=["foam"])
    assert (configs[0].seed, configs[0].split_seed) == (1, 0)


def test_study_keeps_only_the_last_checkpoint_and_no_partial_files(smoke):
    for policy in POLICIES:
        folder = smoke / "runs" / policy / "checkpoints"
        assert sorted(p.name for p in folder.iterdir() if not p.name.startswith(".")) == ["000004", "last"]
        assert not (smoke / "results" / policy / "episodes.partial.jsonl").exists()


def test_rerunning_a_finished_study_redoes_nothing(smoke):
    before = {p: _weights(smoke, p) for p in POLICIES}
    run = run_study(SMOKE, smoke)
    assert run.done == []
    assert run.skipped == ["record", "train foam", "eval foam", "train mt_act", "eval mt_act"]
    assert {p: _weights(smoke, p) for p in POLICIES} == before


def test_status_of_a_finished_study(smoke, capsys):
    status = study_status(smoke)
    assert status["state"] == "finished" and status["eta_s"] == 0
    assert [s["stage"] for s in status["stages"]] == [
        "record", "train foam", "eval foam", "train mt_act", "eval mt_act"]
    assert all(s["state"] == "done" and s["done"] == s["total"] for s in status["stages"])
    # Disk use by part: the frame cache training built is counted apart from the data it came from.
    cache = smoke / "data" / ".foam_cache"
    frames = sum(f.stat().st_size for f in cache.glob("*.npy") if f.name.startswith(("frames-", "goals-")))
    episodes = sum(f.stat().st_size for f in (smoke / "data").rglob("*.hdf5"))
    disk = status["disk"]
    assert frames > 0 and disk["frame_cache"] == frames and episodes <= disk["data"] < episodes + frames
    assert disk["runs"] > 0
    assert "every policy is trained, delete them to free the room" in format_status(status)
    assert cli.main(["study", "status", str(smoke), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["state"] == "finished"


def test_drop_cache_deletes_the_frame_cache_only_once_every_policy_is_trained(smoke, tmp_path, capsys):
    out = tmp_path / "study"
    shutil.copytree(smoke / "data", out / "data")  # with the frame cache training built
    shutil.copy(smoke / "study.toml", out / "study.toml")
    shutil.copytree(smoke / "runs" / "foam", out / "runs" / "foam", symlinks=True)
    cache = frame_cache_files(out / "data")
    assert cache

    assert cli.main(["study", "run", str(SMOKE), "--out", str(out), "--policies", "foam", "--drop-cache"]) == 0
    assert frame_cache_files(out / "data") == cache, "mt_act is not trained yet: it needs the cache"
    assert "or run with --drop-cache" in format_status(study_status(out))
    capsys.readouterr()

    shutil.copytree(smoke / "runs" / "mt_act", out / "runs" / "mt_act", symlinks=True)
    assert cli.main(["study", "run", str(SMOKE), "--out", str(out), "--policies", "mt_act", "--drop-cache"]) == 0
    assert "[drop cache] every policy is trained" in capsys.readouterr().err
    assert frame_cache_files(out / "data") == [] and all(not f.exists() for f in cache)
    assert len(list((out / "data").glob("*.hdf5"))) == 2 and (out / "data" / ".foam_cache").is_dir()
    assert study_status(out)["disk"]["frame_cache"] == 0


def test_report_rebuilds_from_the_small_committed_files_alone(smoke, tmp_path):
    copy = tmp_path / "committed"
    shutil.copy(smoke / "study.toml", tmp_path / "study.toml")
    (copy / "results").mkdir(parents=True)
    shutil.copy(smoke / "study.toml", copy / "study.toml")
    for policy in POLICIES:
        (copy / "results" / policy).mkdir()
        for name in ("results.json", "training.json"):
            shutil.copy(smoke / "results" / policy / name, copy / "results" / policy / name)
    assert cli.main(["study", "report", str(copy)]) == 0
    assert _report(copy) == _report(smoke)
    # Its status says every stage is done (elsewhere), not that training waits.
    status = study_status(copy)
    assert status["state"] == "results only" and status["eta_s"] == 0
    assert all(s["state"] == "done" for s in status["stages"])
    assert status["stages"][0]["note"] == "recorded elsewhere: no data here"
    assert "trained elsewhere" in format_status(status)
    assert status["disk"]["frame_cache"] == status["disk"]["data"] == 0
    assert "frame cache" not in format_status(status)
    # Without one policy's results the table says so instead of failing.
    shutil.rmtree(copy / "results" / "mt_act")
    report = rebuild_report(copy).report
    assert report["not_evaluated"] == ["mt_act"] and report["paired"]["baselines"] == {}
    partly = study_status(copy)
    waiting = {s["stage"]: s["state"] for s in partly["stages"]}
    assert waiting["train foam"] == "done" and waiting["train mt_act"] == waiting["eval mt_act"] == "waiting"
    assert partly["state"] == "results only"  # still no run here: the results came from elsewhere


def test_evaluate_with_every_rollout_done_runs_none_and_writes_the_same_results(smoke, tmp_path):
    from foam.evaluate import evaluate

    results = json.loads((smoke / "results" / "foam" / "results.json").read_text())
    done = [{"task": task, **episode} for task, entry in results["tasks"].items()
            for episode in entry["episodes"]]
    again = evaluate(smoke / "runs" / "foam", ["open_top_drawer"], 2, tmp_path, max_steps=20, videos=0,
                     done=done, progress=lambda record: pytest.fail("ran a rollout that was done"))
    assert again.results == results
    with pytest.raises(ValueError, match="does not plan"):
        evaluate(smoke / "runs" / "foam", ["open_top_drawer"], 1, tmp_path / "x", max_steps=20, videos=0,
                 done=done)


# --- killed and rerun ---------------------------------------------------------------------------

def _killed_run(out: Path, where: str, count: int) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MUJOCO_GL": "egl",
           "HF_HUB_OFFLINE": "1"}
    completed = subprocess.run(
        [sys.executable, "-c", KILLER, where, str(count), "study", "run", str(SMOKE), "--out", str(out)],
        env=env, capture_output=True, text=True, timeout=1800)
    assert completed.returncode == -signal.SIGKILL, completed.stderr[-3000:]


def test_killed_mid_train_and_mid_eval_then_rerun_gives_the_same_report(smoke, tmp_path, capsys):
    out = tmp_path / "study"
    # The same recorded episodes (recording's own resume is tested in test_record).
    shutil.copytree(smoke / "data", out / "data", ignore=shutil.ignore_patterns(".*"))

    _killed_run(out, "train", 3)  # in foam's third step, after its step-2 checkpoint
    checkpoints = out / "runs" / "foam" / "checkpoints"
    assert (checkpoints / "last").resolve().name == "000002"
    assert not (out / "results").exists()
    status = study_status(out)
    assert status["state"] == "interrupted"
    stages = {s["stage"]: s for s in status["stages"]}
    assert stages["train foam"]["done"] == 2 and stages["train foam"]["state"] == "interrupted"
    # Logged step times estimate foam's rest and mt_act's training; no rollout has run yet.
    assert stages["train foam"]["eta_s"] > 0 and stages["train mt_act"]["eta_s"] > 0
    assert status["eta_s"] is None and "eval foam" in status["stages_without_estimate"]
    assert "ETA: at least" in format_status(status)

    _killed_run(out, "eval", 2)  # resumes foam at step 2, then dies in its second rollout
    partial = out / "results" / "foam" / "episodes.partial.jsonl"
    lines = [json.loads(line) for line in partial.read_text().splitlines()]
    assert "header" in lines[0] and len(lines) == 2  # one finished rollout kept
    assert not (out / "results" / "foam" / "results.json").exists()
    assert {s["stage"]: s["state"] for s in study_status(out)["stages"]}["eval foam"] == "interrupted"

    # Moved before the rerun: the partial file's header names the checkpoint by its old path.
    out = out.rename(tmp_path / "moved")
    partial = out / "results" / "foam" / "episodes.partial.jsonl"
    capsys.readouterr()
    run = run_study(SMOKE, out)
    assert run.skipped == ["record", "train foam"] and "eval foam" in run.done
    said = capsys.readouterr().err
    assert "[eval foam] 1 of 2 rollouts" in said and "starting the evaluation over" not in said
    assert _report(out) == _report(smoke)
    for policy in POLICIES:
        assert _results(out, policy) == _results(smoke, policy)
        assert _weights(out, policy) == _weights(smoke, policy)  # exact resume, to the bit
    assert not partial.exists()


def test_one_run_per_folder_and_status_says_it_runs(smoke):
    from foam.study.folder import lock

    with lock(smoke):  # as a run in another process holds it
        assert study_status(smoke)["state"] == "running"
        with pytest.raises(StudyError, match="in use by another `foam study run`"):
            run_study(SMOKE, smoke)
    assert study_status(smoke)["state"] == "finished"


def test_record_only_records_the_episodes_and_trains_nothing(tmp_path, capsys):
    out = tmp_path / "study"
    assert cli.main(["study", "run", str(SMOKE), "--out", str(out), "--record-only"]) == 0
    assert len(list((out / "data").glob("*.hdf5"))) == 2
    assert not (out / "runs").exists()
    report = json.loads((out / "report.json").read_text())
    assert not any(entry["evaluated"] for entry in report["policies"].values())
    assert "record" in json.loads((out / "timings.json").read_text())
    # A later `--policies foam` run, as status sees it from another shell: MT-ACT is not its work.
    from foam.study.folder import RUN_STATE_FILE, lock

    (out / RUN_STATE_FILE).write_text(json.dumps({"pid": 1, "policies": ["foam"], "stage": "train foam"}))
    with lock(out):
        stages = {s["stage"]: s for s in study_status(out)["stages"]}
    assert stages["record"]["state"] == "done" and stages["train foam"]["state"] == "running"
    assert stages["eval foam"]["state"] == "waiting"
    assert stages["train mt_act"]["state"] == stages["eval mt_act"]["state"] == "not in this run"
    # Once no run holds the folder, everything left is the study's work again.
    stopped = study_status(out)
    assert stopped["state"] == "interrupted"
    assert {s["stage"]: s["state"] for s in stopped["stages"]}["train mt_act"] == "waiting"
    # Choosing policies and recording only are one or the other.
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["study", "run", str(SMOKE), "--out", str(out), "--record-only", "--policies", "foam"])
    assert exit_info.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_a_torn_last_line_of_the_partial_file_is_dropped(tmp_path):
    from foam.study.folder import read_jsonl

    path = tmp_path / "p.jsonl"
    path.write_text('{"header": {}}\n{"record": {"seed": 1}}\n{"record": {"se')
    assert read_jsonl(path) == [{"header": {}}, {"record": {"seed": 1}}]


# --- paired statistics --------------------------------------------------------------------------

@pytest.mark.parametrize(("b", "c", "p"), [
    (0, 0, 1.0), (5, 5, 1.0), (0, 5, 0.0625), (1, 9, 0.021484375), (3, 12, 0.03515625),
    (0, 10, 2 / 1024), (4, 6, 0.75390625), (12, 3, 0.03515625),
])
def test_mcnemar_exact_known_values(b, c, p):
    assert mcnemar_exact(b, c) == pytest.approx(p, abs=0, rel=1e-12)


def test_mcnemar_exact_agrees_with_scipys_binomial_test():
    stats = pytest.importorskip("scipy.stats")
    for b in range(13):
        for c in range(13):
            if b + c:
                assert mcnemar_exact(b, c) == pytest.approx(stats.binomtest(b, b + c, 0.5).pvalue, rel=1e-9)
    with pytest.raises(ValueError, match="count"):
        mcnemar_exact(-1, 2)


def test_pairs_are_matched_by_seed_and_pooled_over_tasks():
    first = [{"seed": s, "success": s % 2 == 0} for s in range(10)]  # 0, 2, 4, 6, 8 succeed
    second = [{"seed": s, "success": s < 3} for s in range(1, 12)]  # 1, 2 succeed; 10, 11 unpaired
    entry = paired_counts(first, second)
    assert entry["pairs"] == 9 and entry["unpaired"] == 3  # seed 0 on one side, 10 and 11 on the other
    assert (entry["both"], entry["reference_only"], entry["baseline_only"]) == (1, 3, 1)
    assert entry["difference"] == pytest.approx((4 - 2) / 9)
    assert entry["p_value"] == mcnemar_exact(3, 1)
    total = pooled([entry, entry])
    assert (total["pairs"], total["reference_only"], total["baseline_only"]) == (18, 6, 2)
    assert total["p_value"] == mcnemar_exact(6, 2) and total["tasks"] == 2


# --- the study file -----------------------------------------------------------------------------

BAD_STUDIES = [
    ("steps = 4", "steps = 0", "train.steps = 0 is invalid; set it to an integer >= 1"),
    ("steps = 4", "steps = 4\nsplit_seed = -1", "train.split_seed = -1 is invalid; set it to an integer >= 0"),
    ("steps = 4", "stepz = 4", "train.stepz is not a known key; did you mean steps?"),
    ("steps = 4", 'steps = 4\nschedule = "cosinus"',
     "train.schedule = 'cosinus' is invalid; choose one of constant, cosine"),
    ("d_model = 32", "d_modle = 32", "train.set.d_modle is not a PolicyConfig field; did you mean d_model?"),
    ('"features.image_size" = [32, 40]', '"features.image_size" = [16, 40]', "gives an invalid policy config"),
    ('tasks = ["open_top_drawer"]', 'tasks = ["open_top_drawr"]', "data.tasks names an unknown task"),
    ("[policies.mt_act]", "[policies.fooam]", "policies.fooam.policy is missing"),
    ('reference = "foam"', 'reference = "baku"', "study.reference = 'baku' is not one of the policies"),
    ("trials = 2", "trials = ", "is not valid TOML"),
    ("[eval]", "[evaluation]", "evaluation is not a known key; known keys: data, eval, policies, select, study, train"),
    ("[policies.foam]", "[select]\ntrials = 1\n[policies.foam]",
     "select.trials = 1 has one checkpoint to choose from (train.keep_last = 1); raise train.keep_last"),
    ("keep_last = 1", "keep_last = 2\n[select]\ntrials = 1\nseed = 1",
     "select.seed = 1 runs seeds 1..1, which the evaluation uses too (0..1); choose a seed of at least 2"),
]


@pytest.mark.parametrize(("old", "new", "message"), BAD_STUDIES)
def test_a_bad_study_file_is_one_line_naming_the_file_key_and_fix(tmp_path, capsys, old, new, message):
    bad = tmp_path / "bad.toml"
    assert old in SMOKE.read_text()
    bad.write_text(SMOKE.read_text().replace(old, new))
    out = tmp_path / "out"
    assert cli.main(["study", "run", str(bad), "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith(f"foam study: error: {bad}: ") and "\n" not in error
    assert message in error
    assert not out.exists()  # checked before anything is written


def _extending(folder: Path, parent: str | Path, body: str = "", name: str = "child.toml") -> Path:
    path = folder / name
    path.write_text(f'[study]\nextends = "{parent}"\n{body}')
    return path


def test_a_study_extends_another_table_by_table_and_replaces_its_policies(tmp_path):
    parent = load_study(SMOKE)
    child = load_study(_extending(tmp_path, SMOKE, "[train]\nsteps = 8\n[train.set]\nkl_weight = 5.0\n[policies.foam]\n"))
    assert child.name == "child"  # its own file's name, not its parent's
    assert (child.data, child.eval, child.select) == (parent.data, parent.eval, parent.select)
    assert child.train == dataclasses.replace(parent.train, steps=8, overrides={**parent.train.overrides, "kl_weight": 5.0})
    # [train.set] merges key by key (the parent's widths and image size stay); [policies] is replaced whole.
    assert child.names == ["foam"]
    assert child.policy("foam").overrides == {**parent.policy("foam").overrides, "kl_weight": 5.0}
    # A chain, with a path relative to the extending file.
    grandchild = load_study(_extending(tmp_path, "child.toml", 'name = "third"\n[eval]\ntrials = 3\n', "third.toml"))
    assert (grandchild.name, grandchild.eval.trials, grandchild.train.steps, grandchild.names) == ("third", 3, 8, ["foam"])


@pytest.mark.parametrize(("extends", "message"), [
    ('"missing.toml"', "study.extends names"),
    ('"bad.toml"', "study.extends = 'bad.toml' closes a loop (bad.toml -> bad.toml); let one study"),
    ("3", "study.extends = 3 is invalid; give the parent study's path relative to this file"),
])
def test_a_bad_extends_is_one_line_naming_the_file(tmp_path, capsys, extends, message):
    bad = tmp_path / "bad.toml"
    bad.write_text(f"[study]\nextends = {extends}\n")
    out = tmp_path / "out"
    assert cli.main(["study", "run", str(bad), "--out", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith(f"foam study: error: {bad}: ") and "\n" not in error
    assert message in error
    assert not out.exists()


def test_the_folder_copy_of_an_extending_study_stands_alone(smoke, tmp_path):
    folder = tmp_path / "folder"
    shutil.copytree(smoke, folder)  # follows checkpoints/last: a folder now, the runs stay trained
    assert not (folder / "runs" / "foam" / "checkpoints" / "last").is_symlink()
    child = _extending(tmp_path, SMOKE)  # the smoke study under another file: the same experiment
    run = run_study(child, folder)
    # Nothing runs again: results name their checkpoint by its place in the folder, not its path.
    assert run.done == [] and run.skipped == ["record", "train foam", "eval foam", "train mt_act", "eval mt_act"]
    copy = (folder / "study.toml").read_text()
    assert "extends" not in copy.split("\n\n", 1)[1] and load_study(folder / "study.toml") == load_study(child)
    child.unlink()
    assert rebuild_report(folder).report["policies"].keys() == set(POLICIES)


def test_a_checkpoint_is_known_by_its_place_in_the_study_folder(tmp_path):
    from foam.study.runner import _checkpoint_place, _same_header

    here = tmp_path / "here" / "runs" / "foam" / "checkpoints"
    copied_last = here / "last"  # a copy that followed the link: a folder holding step 4's state
    (copied_last / "training_state").mkdir(parents=True)
    (copied_last / "training_state" / "state.json").write_text(json.dumps({"step": 4}))
    step4 = _checkpoint_place("/elsewhere/study/runs/foam/checkpoints/000004")
    assert _checkpoint_place(here / "000004") == step4 == _checkpoint_place(copied_last)
    assert _checkpoint_place(here / "000002") != step4
    assert _checkpoint_place("/elsewhere/study/runs/mt_act/checkpoints/000004") != step4
    header = {"checkpoint": str(here / "000004"), "seed": 0}
    assert _same_header({**header, "checkpoint": "/old/runs/foam/checkpoints/000004"}, header)
    assert not _same_header({**header, "checkpoint": "/old/runs/foam/checkpoints/000002"}, header)
    assert not _same_header({**header, "seed": 1}, header) and not _same_header(None, header)


def test_unknown_policies_and_another_study_in_the_same_folder_are_refused(smoke, tmp_path, capsys):
    assert cli.main(["study", "run", str(SMOKE), "--out", str(tmp_path / "o"), "--policies", "bakuu"]) == 2
    assert "--policies bakuu: not in the study; its policies are foam, mt_act" in capsys.readouterr().err
    changed = tmp_path / "changed.toml"
    changed.write_text(SMOKE.read_text().replace("steps = 4", "steps = 5"))
    before = (smoke / "study.toml").read_text()
    assert cli.main(["study", "run", str(changed), "--out", str(smoke)]) == 2
    error = capsys.readouterr().err
    assert "was started from another study (train.steps = 4 (now 5))" in error and error.count("\n") == 1
    assert (smoke / "study.toml").read_text() == before


STUDY_FILES = sorted((REPO / "studies").glob("*.toml"))


@pytest.mark.parametrize("path", STUDY_FILES, ids=[path.stem for path in STUDY_FILES])
def test_every_committed_study_file_loads_under_its_own_name(path):
    # Most extend another: an edit to a parent must leave every child valid.
    assert load_study(path).name == path.stem


def test_committed_studies_load_with_the_documented_scale():
    cpu = load_study(REPO / "studies" / "cpu.toml")
    assert cpu.names == ["foam", "foam_no_fa", "gimg_act", "mt_act", "baku"]
    assert cpu.train.preset == "cpu_precise" and cpu.data.size == (240, 320) and cpu.data.episodes == 24
    assert 3000 <= cpu.train.steps <= 6000 and cpu.train.batch_size == 16 and cpu.eval.trials >= 20
    assert all(p.overrides["features"]["image_size"] == [96, 144] for p in cpu.policies)
    paper = load_study(REPO / "studies" / "paper.toml")
    assert paper.data.size == (480, 640) and paper.data.episodes == 50 and paper.eval.trials == 50
    assert paper.train.preset == "paper" and all(p.preset == "paper" for p in paper.policies)
    # The budget check is cpu.toml with twice the steps: same data, recipe and evaluation.
    # cpu_goal.toml is cpu.toml at the final recipe's preset, nothing else changed.
    goal = load_study(REPO / "studies" / "cpu_goal.toml")
    assert goal.train.preset == "cpu_goal" and goal.names == cpu.names
    assert goal.data == cpu.data and goal.eval == cpu.eval
    assert dataclasses.replace(goal.train, preset=cpu.train.preset) == cpu.train
    assert [(p.preset, p.overrides) for p in goal.policies] == [("cpu_goal", p.overrides) for p in cpu.policies]
    # Its second training seed changes the training seed and nothing else: rollouts pair with it.
    seed1 = load_study(REPO / "studies" / "cpu_goal_seed1.toml")
    assert seed1.train.seed == 1 and dataclasses.replace(seed1.train, seed=goal.train.seed) == goal.train
    assert (seed1.data, seed1.eval, seed1.policies) == (goal.data, goal.eval, goal.policies)
    # Its budget check doubles the steps and changes nothing else (a step-6,000 run resumes into it).
    _assert_doubles_the_steps_only(load_study(REPO / "studies" / "cpu_goal_budget.toml"), goal)
    budget = load_study(REPO / "studies" / "cpu_budget.toml")
    assert budget.names == ["foam", "mt_act", "baku", "gimg_act", "foam_no_fa"]
    assert budget.train.steps == 2 * cpu.train.steps
    assert budget.data == cpu.data and budget.eval == cpu.eval
    assert all(budget.policy(name) == cpu.policy(name) for name in budget.names)
    same = {"steps", "save_every", "keep_last"}
    assert {k: v for k, v in vars(budget.train).items() if k not in same} == \
        {k: v for k, v in vars(cpu.train).items() if k not in same}


def _assert_doubles_the_steps_only(budget, study):
    """A budget check: twice the steps, nothing else changed, so a run of `study` resumes into it
    (the trainer lets only run-control fields, steps among them, differ)."""
    assert budget.train.steps == 2 * study.train.steps
    assert dataclasses.replace(budget.train, steps=study.train.steps) == study.train
    assert (budget.data, budget.eval, budget.policies) == (study.data, study.eval, study.policies)


def _assert_same_recipe_and_budget(study, reference):
    """Everything but the tasks: policies, training, data size and evaluation settings."""
    assert study.names == reference.names and study.train == reference.train
    assert all(study.policy(name) == reference.policy(name) for name in reference.names)
    assert (study.data.episodes, study.data.size) == (reference.data.episodes, reference.data.size)
    assert {k: v for k, v in vars(study.eval).items() if k != "tasks"} == \
        {k: v for k, v in vars(reference.eval).items() if k != "tasks"}


def test_object_study_is_cpu_goal_on_the_28_object_tasks():
    from foam.sim.registry import select_tasks

    cpu, objects = (load_study(REPO / "studies" / f"{name}.toml") for name in ("cpu_goal", "cpu_objects"))
    recorded, evaluated = (sorted(task.name for task in select_tasks(list(tasks)))
                           for tasks in (objects.data.tasks, objects.eval.tasks))
    assert len(recorded) == 28 and evaluated == recorded
    assert {task.category for task in select_tasks(list(objects.eval.tasks))} == {"cabinet", "dual_arm", "locker",
                                                                                 "others"}
    # None of cpu_goal.toml's tasks: its committed results stay what they are.
    assert not set(recorded) & {task.name for task in select_tasks(list(cpu.eval.tasks))}
    _assert_same_recipe_and_budget(objects, cpu)
    # Its budget check doubles the steps and changes nothing else (a step-6,000 run resumes into it).
    _assert_doubles_the_steps_only(load_study(REPO / "studies" / "cpu_objects_budget.toml"), objects)


def test_markers_and_transfer_study_is_cpu_goal_on_the_40_remaining_block_tasks():
    from foam.sim.registry import select_tasks

    cpu, objects, blocks = (load_study(REPO / "studies" / f"{name}.toml")
                            for name in ("cpu_goal", "cpu_objects", "cpu_markers_transfer"))
    recorded, evaluated = (sorted(task.name for task in select_tasks(list(tasks)))
                           for tasks in (blocks.data.tasks, blocks.eval.tasks))
    assert len(recorded) == 40 and evaluated == recorded
    categories = [task.category for task in select_tasks(list(blocks.eval.tasks))]
    assert (categories.count("block"), categories.count("dual_arm")) == (32, 8)
    # None of the other studies' tasks: their committed results stay what they are.
    for other in (cpu, objects):
        assert not set(recorded) & {task.name for task in select_tasks(list(other.eval.tasks))}
    _assert_same_recipe_and_budget(blocks, cpu)
    # Its budget check doubles the steps and changes nothing else (a step-6,000 run resumes into it).
    budget = load_study(REPO / "studies" / "cpu_markers_transfer_budget.toml")
    _assert_doubles_the_steps_only(budget, blocks)
    # The second doubles it again (a step-12,000 run of the first resumes into it).
    _assert_doubles_the_steps_only(load_study(REPO / "studies" / "cpu_markers_transfer_budget_24k.toml"), budget)
    # Its second training seed: nothing else differs, so `foam study pool` takes the two folders.
    seed1 = load_study(REPO / "studies" / "cpu_markers_transfer_budget_seed1.toml")
    assert seed1.train == dataclasses.replace(budget.train, seed=1)
    assert (seed1.data, seed1.eval, seed1.policies) == (budget.data, budget.eval, budget.policies)
    # Its cosine variant: the learning-rate schedule and the kept checkpoints differ, nothing else.
    cosine = load_study(REPO / "studies" / "cpu_markers_transfer_budget_cosine.toml")
    assert cosine.train == dataclasses.replace(budget.train, schedule="cosine", keep_last=3)
    assert (cosine.data, cosine.eval, cosine.policies) == (budget.data, budget.eval, budget.policies)
    # Its second seed is the seed-1 study with the same two changes, so the two cosine runs pool.
    cosine1 = load_study(REPO / "studies" / "cpu_markers_transfer_budget_seed1_cosine.toml")
    assert cosine1.train == dataclasses.replace(seed1.train, schedule="cosine", keep_last=3)
    assert cosine1.train == dataclasses.replace(cosine.train, seed=1)
    assert (cosine1.data, cosine1.eval, cosine1.policies) == (budget.data, budget.eval, budget.policies)
    # Seed 1 on seed 0's train/val split: only the split seed differs, so it pools with either.
    split0 = load_study(REPO / "studies" / "cpu_markers_transfer_budget_seed1_split0_cosine.toml")
    assert split0.train == dataclasses.replace(cosine1.train, split_seed=0)
    assert (split0.data, split0.eval, split0.policies) == (budget.data, budget.eval, budget.policies)
    # Each seed's 1,000-step continuation (that seed's 12,000-step run resumes into it): only the
    # step count differs, so the two pool as seeds 0 and 1 of one study.
    for name, parent in (("cpu_markers_transfer_budget_13k", budget), ("cpu_markers_transfer_budget_seed1_13k", seed1)):
        later = load_study(REPO / "studies" / f"{name}.toml")
        assert later.train == dataclasses.replace(parent.train, steps=13000)
        assert (later.data, later.eval, later.policies) == (parent.data, parent.eval, parent.policies)


def test_foresight_study_varies_only_the_foresight_weight_of_the_budget_study():
    from foam.policy.config import PolicyConfig

    budget, foresight = (load_study(REPO / "studies" / f"{name}.toml")
                         for name in ("cpu_markers_transfer_budget", "cpu_markers_transfer_foresight"))
    # Same data, recipe, budget and evaluation: the budget study's FoAM and FoAM w/o FA runs are its.
    assert (foresight.data, foresight.train, foresight.eval) == (budget.data, budget.train, budget.eval)
    assert foresight.names == ["foam", "foam_fw05", "foam_no_fa"]
    assert all(foresight.policy(name) == budget.policy(name) for name in ("foam", "foam_no_fa"))
    variant, foam = foresight.policy("foam_fw05"), foresight.policy("foam")
    assert variant.policy == "foam" and variant.preset == foam.preset
    assert {k: v for k, v in variant.overrides.items() if k != "foresight_weight"} == foam.overrides
    assert variant.overrides["foresight_weight"] == 0.5
    assert PolicyConfig.preset("foam", foam.preset).foresight_weight == 2.0  # the paper's beta


COMMITTED_STUDIES = sorted(path.parent for path in (REPO / "docs" / "results").glob("*/study.toml"))


@pytest.mark.parametrize("folder", COMMITTED_STUDIES, ids=[folder.name for folder in COMMITTED_STUDIES])
def test_committed_report_is_what_its_committed_results_rebuild(folder):
    """docs/results.md quotes these reports: each must be what `foam study report` makes of the
    committed study.toml, results and timings today, not what an older report builder wrote."""
    from foam.study.report import build_report, report_markdown

    timings = json.loads((folder / "timings.json").read_text()) if (folder / "timings.json").is_file() else {}
    built = json.loads(json.dumps(build_report(folder, load_study(folder / "study.toml"), timings)))
    assert built == json.loads((folder / "report.json").read_text())
    assert report_markdown(built) == (folder / "report.md").read_text()
    assert (folder / "report.png").is_file() == any(entry["evaluated"] for entry in built["policies"].values())


def test_committed_studies_are_found():
    assert {"study_cpu", "study_cpu_goal", "study_cpu_markers_transfer_budget"} <= \
        {folder.name for folder in COMMITTED_STUDIES}


# --- checkpoint selection on validation seeds ----------------------------------------------------

def test_kept_steps_are_the_candidates_training_leaves():
    from foam.study.config import TrainSpec
    from foam.study.folder import kept_steps

    def kept(steps, save_every, keep_last):
        return kept_steps(TrainSpec(preset="cpu", steps=steps, batch_size=2, save_every=save_every,
                                    keep_last=keep_last))

    assert kept(4, 2, 2) == [2, 4] and kept(4, 2, 1) == [4]
    assert kept(12000, 3000, 3) == [6000, 9000, 12000]
    assert kept(5, 2, 3) == [2, 4, 5]  # the last step is always saved


def test_the_most_validation_successes_win_and_ties_go_to_the_later_step():
    from foam.study.runner import choose_checkpoint

    rows = [{"step": 2, "successes": 3}, {"step": 4, "successes": 5}, {"step": 6, "successes": 5},
            {"step": 8, "successes": 1}]
    assert choose_checkpoint(rows)["step"] == 6
    assert choose_checkpoint(rows[:2] + rows[3:])["step"] == 4
    with pytest.raises(StudyError, match="no checkpoint to choose from"):
        choose_checkpoint([])


def test_selection_evaluates_every_kept_checkpoint_on_its_own_seeds_and_the_best_one(smoke, tmp_path):
    from foam.evaluate import EVAL_SEED_BASE
    from foam.study.runner import choose_checkpoint

    study = tmp_path / "select.toml"
    study.write_text(SMOKE.read_text().replace("keep_last = 1", "keep_last = 2")
                     + "\n[select]\ntrials = 1\nseed = 500\n")
    out = tmp_path / "study"
    shutil.copytree(smoke / "data", out / "data", ignore=shutil.ignore_patterns(".*"))
    run = run_study(study, out, ["foam"])
    assert run.done == ["train foam", "select foam 000002", "select foam 000004", "eval foam"]
    res = out / "results" / "foam"
    selection = json.loads((res / "selection.json").read_text())
    assert [c["step"] for c in selection["candidates"]] == [2, 4]
    for candidate in selection["candidates"]:
        validation = json.loads((res / "select" / f"{candidate['step']:06d}" / "results.json").read_text())
        assert validation["config"]["step"] == candidate["step"]
        seeds = [e["seed"] for e in validation["tasks"]["open_top_drawer"]["episodes"]]
        assert seeds == [EVAL_SEED_BASE + 500] and candidate["rollouts"] == 1
        assert candidate["successes"] == validation["overall"]["all"]["successes"]
    chosen = choose_checkpoint(selection["candidates"])["step"]
    assert selection["chosen"] == chosen
    # The test evaluation ran the chosen checkpoint on the usual seeds, and the report says so.
    results = json.loads((res / "results.json").read_text())
    assert results["config"]["step"] == chosen and results["config"]["seed"] == 0
    assert {e["seed"] for e in results["tasks"]["open_top_drawer"]["episodes"]} == {EVAL_SEED_BASE, EVAL_SEED_BASE + 1}
    report = json.loads((out / "report.json").read_text())
    assert report["policies"]["foam"]["step"] == chosen
    assert report["policies"]["foam"]["selection"]["chosen"] == chosen
    assert "## Checkpoint selection" in (out / "report.md").read_text()
    stages = {s["stage"]: s for s in study_status(out)["stages"]}
    assert stages["select foam"]["state"] == "done" and stages["select foam"]["total"] == 2
    assert stages["select mt_act"]["state"] == "waiting"
    again = run_study(study, out, ["foam"])
    assert again.done == [] and "select foam 000002" in again.skipped and "eval foam" in again.skipped


# --- foam train --keep-last ---------------------------------------------------------------------

def test_keep_last_keeps_the_newest_checkpoints_and_still_resumes(fake_language, tmp_path):
    from foam.data.episode import write_episode
    from foam.data.synthetic import synthetic_episode
    from foam.train import TrainConfig, train

    data = tmp_path / "data"
    rng = np.random.default_rng(0)
    for index in range(2):
        write_episode(data / f"open_top_drawer_ep{index:05d}.hdf5", synthetic_episode(
            rng, length=12, image_size=(32, 40), task="open_top_drawer", instruction="open", seed=index))
    overrides = load_study(SMOKE).policy("foam").overrides
    options = dict(policy="foam", data=data, out=tmp_path / "run", preset="cpu", steps=3, batch_size=2,
                   save_every=1, eval_every=0, val_fraction=0.0, num_workers=0, keep_last=2,
                   policy_overrides=overrides)
    train(TrainConfig(**options))
    checkpoints = tmp_path / "run" / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000002", "000003", "last"]
    train(TrainConfig(**{**options, "steps": 4, "resume": True}))
    assert sorted(p.name for p in checkpoints.iterdir()) == ["000003", "000004", "last"]
    assert (checkpoints / "last").resolve().name == "000004"
    with pytest.raises(ValueError, match="keep_last=0 is invalid"):
        TrainConfig(**{**options, "keep_last": 0})
    args = cli.build_parser().parse_args(["train", "--policy", "foam", "--data", "d", "--out", "o",
                                          "--keep-last", "3"])
    assert args.keep_last == 3
