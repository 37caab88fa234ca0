"""`foam study pool`: several training runs of one study, pooled per policy and per claim."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from foam.cli import main
from foam.errors import InputFileError
from foam.report import build_results
from foam.study.paired import mcnemar_exact
from foam.study.seeds import pool_report, write_pooled_report

SMOKE = Path(__file__).resolve().parents[1] / "studies" / "smoke.toml"
CATEGORIES = {"pick_red_block": "block", "pick_purple_block": "unseen"}


def _run(folder: Path, seed: int, successes: dict[str, dict[str, int]], steps: int = 4,
         split_seed: int | None = None) -> Path:
    """A study folder trained with ``seed``: successes[policy][task] of 10 trials succeed (the first ones)."""
    folder.mkdir()
    split = "" if split_seed is None else f"split_seed = {split_seed}\n"
    text = SMOKE.read_text().replace("steps = 4\n", f"steps = {steps}\nseed = {seed}\n{split}", 1)
    (folder / "study.toml").write_text(text)
    for policy, tasks in successes.items():
        episodes = [{"task": task, "seed": i, "success": i < count} for task, count in tasks.items() for i in range(10)]
        results = build_results(episodes, CATEGORIES, {"step": steps})
        (folder / "results" / policy).mkdir(parents=True)
        (folder / "results" / policy / "results.json").write_text(json.dumps(results))
    return folder


@pytest.fixture
def runs(tmp_path):
    return [
        _run(tmp_path / "seed0", 0, {"foam": {"pick_red_block": 10, "pick_purple_block": 2},
                                     "mt_act": {"pick_red_block": 5, "pick_purple_block": 2}}),
        _run(tmp_path / "seed1", 1, {"foam": {"pick_red_block": 6, "pick_purple_block": 0},
                                     "mt_act": {"pick_red_block": 5, "pick_purple_block": 3}}),
        _run(tmp_path / "seed2", 2, {"foam": {"pick_red_block": 4, "pick_purple_block": 1}}),  # mt_act not run
    ]


def test_medians_over_runs_and_claims_pooled_over_every_runs_pairs(runs, tmp_path):
    report = pool_report(runs)
    assert report["seeds"] == report["split_seeds"] == [0, 1, 2]
    foam, mt_act = report["policies"]["foam"], report["policies"]["mt_act"]
    assert foam["runs"] == [0, 1, 2] and mt_act["runs"] == [0, 1]
    block = foam["columns"]["block"]
    assert block["runs"] == {"0": 1.0, "1": 0.6, "2": 0.4}
    assert (block["median"], block["min"], block["max"]) == (0.6, 0.4, 1.0)
    assert mt_act["columns"]["unseen"]["median"] == pytest.approx(0.25)

    claim = next(c for c in report["claims"] if (c["second"], c["group"]) == ("mt_act", "seen"))
    # Seed 0: 5-0, seed 1: 1-0; neither alone is significant, the six together are; seed 2 has no mt_act.
    assert [(r["seed"], r["reference_only"], r["baseline_only"]) for r in claim["per_run"]] == [(0, 5, 0), (1, 1, 0)]
    assert [r["verdict"] for r in claim["per_run"]] == ["cannot be told apart at this scale"] * 2
    pooled = claim["pooled"]
    assert (pooled["runs"], pooled["pairs"], pooled["reference_only"], pooled["baseline_only"]) == (2, 20, 6, 0)
    assert pooled["p_value"] == mcnemar_exact(6, 0) < 0.05 and claim["verdict"] == "holds"
    unseen = next(c for c in report["claims"] if (c["first"], c["second"], c["group"]) == ("foam", "mt_act", "unseen"))
    assert (unseen["pooled"]["reference_only"], unseen["pooled"]["baseline_only"]) == (0, 3)
    baku = next(c for c in report["claims"] if c["second"] == "baku")
    assert baku["pooled"] is None and baku["verdict"] == "not measured" and baku["per_run"] == []

    written = write_pooled_report(runs, tmp_path / "pooled")
    assert json.loads(written.json.read_text()) == report
    markdown = written.markdown.read_text()
    assert "| foam | 3 | 60.0% [40.0%–100.0%] |" in markdown
    assert "| mt_act | 2 | 50.0% [50.0%–50.0%] |" in markdown
    assert "| mt_act | 1 | 50.0% | 50.0% | 30.0% |" in markdown  # mt_act's seed-1 run
    assert "| foam vs mt_act | seen | 2 | 30.0% | 6–0 |" in markdown
    assert "seed 0: 50.0%, 5–0, p = 0.0625; seed 1: 10.0%, 1–0, p = 1 |" in markdown
    assert written.plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"- `{runs[1]}`: training seed 1, train/val split of seed 1" in markdown


def test_runs_that_fix_the_split_pool_and_the_report_names_their_split(runs, tmp_path):
    # Seed 1 trained on seed 0's train/val split: it differs from runs[0] only in the training.
    same_split = _run(tmp_path / "seed1_split0", 1, {"foam": {"pick_red_block": 7}}, split_seed=0)
    report = pool_report([runs[0], same_split])
    assert (report["seeds"], report["split_seeds"]) == ([0, 1], [0, 0])
    markdown = write_pooled_report([runs[0], same_split], tmp_path / "pooled").markdown.read_text()
    assert f"- `{same_split}`: training seed 1, train/val split of seed 0" in markdown


def test_pooling_refuses_runs_that_differ_in_more_than_the_seed(runs, tmp_path, capsys):
    other = _run(tmp_path / "longer", 3, {"foam": {"pick_red_block": 1}}, steps=8)
    with pytest.raises(InputFileError, match=r"train.steps = 8 where the first has 4"):
        pool_report([runs[0], other])
    twin = _run(tmp_path / "twin", 1, {"foam": {"pick_red_block": 1}})
    with pytest.raises(InputFileError, match="trains with seed 1, as .*seed1/study.toml does"):
        pool_report([runs[0], runs[1], twin])
    with pytest.raises(ValueError, match="at least two"):
        pool_report(runs[:1])
    # Into a study folder it would overwrite that run's own report: refused, nothing written.
    before = sorted(p.name for p in runs[0].iterdir())
    assert main(["study", "pool", str(runs[0]), str(runs[1]), "--out", str(runs[0])]) == 2
    assert "is a study folder" in capsys.readouterr().err and sorted(p.name for p in runs[0].iterdir()) == before
    # A policy with one run shows its rate, not a range of one.
    alone = write_pooled_report(runs[1:], tmp_path / "alone").markdown.read_text()
    assert "| mt_act | 1 | 50.0% (one run) | 50.0% (one run) | 30.0% (one run) |" in alone
    assert main(["study", "pool", str(runs[0]), str(other), "--out", str(tmp_path / "x")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "differ in [train] seed" in error and not (tmp_path / "x").exists()


def test_study_report_rebuilds_a_pooled_folder_from_the_folders_it_names(runs, tmp_path, monkeypatch, capsys):
    # Pooled by relative paths from tmp_path, rebuilt from another working directory: the folders
    # are found from a folder above the report, and the report records them as before.
    monkeypatch.chdir(tmp_path)
    written = write_pooled_report([Path("seed0"), Path("seed1")], Path("reports") / "pooled")
    out = tmp_path / "reports" / "pooled"
    before = {name: (out / name).read_bytes() for name in ("report.json", "report.md")}
    (out / "report.md").unlink()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert main(["study", "report", str(out)]) == 0
    assert {name: (out / name).read_bytes() for name in before} == before
    assert json.loads(before["report.json"])["folders"] == ["seed0", "seed1"] and (out / written.plot.name).is_file()
    capsys.readouterr()

    # A named folder that moved: one line naming it and the fix, nothing rewritten.
    (tmp_path / "seed1").rename(tmp_path / "moved")
    assert main(["study", "report", str(out)]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "built from seed1" in error and "foam study pool" in error
    assert {name: (out / name).read_bytes() for name in before} == before
    # A folder with neither a study file nor a derived report is still no study folder.
    assert main(["study", "report", str(elsewhere)]) == 2
    assert "is not a study folder" in capsys.readouterr().err


def test_status_of_a_pooled_folder_tells_whether_its_report_is_up_to_date(runs, tmp_path, capsys):
    from foam.study import format_status, study_status

    out = tmp_path / "pooled"
    write_pooled_report(runs[:2], out)
    status = study_status(out)
    assert (status["derived"], status["state"], status["problem"]) == ("pool", "up to date", None)
    assert [(s["folder"], s["evaluated"]) for s in status["sources"]] == [
        (str(runs[0]), ["foam", "mt_act"]), (str(runs[1]), ["foam", "mt_act"])]
    assert main(["study", "status", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith(f"pooled report in {out} (`foam study pool` of 2 study folders): up to date")
    assert printed.count("results only, 2/2 policies evaluated") == 2
    # A source evaluated again since: the report no longer holds what its folders give.
    (runs[1] / "results" / "foam" / "results.json").unlink()
    (runs[1] / "results").rename(tmp_path / "old_results")
    _run(tmp_path / "again", 1, {"foam": {"pick_red_block": 9, "pick_purple_block": 0},
                                 "mt_act": {"pick_red_block": 5, "pick_purple_block": 3}})
    (tmp_path / "again" / "results").rename(runs[1] / "results")
    stale = study_status(out)
    assert stale["state"] == "stale" and f"foam study report {out}" in stale["problem"]
    assert main(["study", "report", str(out)]) == 0 and study_status(out)["state"] == "up to date"
    # A source whose study now differs in more than the seed: the folders no longer pool.
    text = (runs[1] / "study.toml").read_text()
    (runs[1] / "study.toml").write_text(text.replace("steps = 4\n", "steps = 8\n", 1))
    broken = study_status(out)
    assert broken["state"] == "cannot rebuild" and "train.steps = 8 where the first has 4" in broken["problem"]
    (runs[1] / "study.toml").write_text(text)
    # A source that moved: said, not raised, with the fix.
    runs[1].rename(tmp_path / "moved")
    missing = study_status(out)
    assert missing["state"] == "sources missing" and f"built from {runs[1]}" in missing["problem"]
    assert "not found" in format_status(missing) and "foam study pool FOLDER..." in format_status(missing)


REPO = SMOKE.parents[1]
POOLED = sorted(path.parent for path in (REPO / "docs" / "results").glob("*/report.json")
                if "seeds" in json.loads(path.read_text()))


@pytest.mark.parametrize("folder", POOLED, ids=[path.name for path in POOLED])
def test_a_committed_pooled_report_is_what_its_folders_pool_to(folder):
    committed = json.loads((folder / "report.json").read_text())
    assert pool_report([REPO / path for path in committed["folders"]], committed["folders"]) == committed


def test_committed_pooled_reports_are_found():
    assert "study_cpu_goal_pooled" in {path.name for path in POOLED}
