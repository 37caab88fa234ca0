"""`foam study combine`: studies of disjoint tasks joined into one Table I."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from foam.cli import main
from foam.errors import InputFileError
from foam.report import build_results
from foam.study.combine import combine_report, write_combined_report
from foam.study.paired import mcnemar_exact
from foam.study.status import study_status

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "studies" / "smoke.toml"
CATEGORIES = {"pick_left_red_block": "block", "pick_left_purple_block": "unseen", "open_top_drawer": "cabinet",
              "close_top_drawer": "cabinet"}


def _study(folder: Path, tasks: list[str], successes: dict[str, dict[str, int]], steps: int = 4) -> Path:
    """A study folder of ``tasks``: successes[policy][task] of 10 trials succeed (the first ones)."""
    folder.mkdir()
    listed = json.dumps(tasks)
    text = (SMOKE.read_text().replace('tasks = ["open_top_drawer"]', f"tasks = {listed}")
            .replace("steps = 4\n", f"steps = {steps}\n", 1).replace('name = "smoke"', f'name = "{folder.name}"'))
    (folder / "study.toml").write_text(text)
    for policy, per_task in successes.items():
        episodes = [{"task": task, "seed": i, "success": i < count} for task, count in per_task.items()
                    for i in range(10)]
        results = build_results(episodes, CATEGORIES, {"policy": policy, "step": steps})
        (folder / "results" / policy).mkdir(parents=True)
        (folder / "results" / policy / "results.json").write_text(json.dumps(results))
    return folder


@pytest.fixture
def groups(tmp_path):
    return [
        _study(tmp_path / "blocks", ["pick_left_red_block", "pick_left_purple_block"],
               {"foam": {"pick_left_red_block": 9, "pick_left_purple_block": 2},
                "mt_act": {"pick_left_red_block": 5, "pick_left_purple_block": 2}}),
        _study(tmp_path / "drawers", ["open_top_drawer", "close_top_drawer"],
               {"foam": {"open_top_drawer": 6, "close_top_drawer": 10},
                "mt_act": {"open_top_drawer": 4, "close_top_drawer": 10}}),
    ]


def test_every_category_from_its_folder_and_claims_pooled_over_every_task(groups, tmp_path):
    report = combine_report(groups)
    foam = report["policies"]["foam"]
    assert set(foam["tasks"]) == set(CATEGORIES)
    assert foam["categories"]["block"]["success_rate"] == 0.9  # from the first folder
    assert foam["categories"]["cabinet"]["success_rate"] == pytest.approx(0.8)  # (6 + 10) / 20, the second
    assert foam["overall"]["seen"]["success_rate"] == pytest.approx((0.9 + 0.6 + 1.0) / 3)  # mean over seen tasks
    assert foam["categories"]["unseen"]["success_rate"] == 0.2
    # Paired over every seen task of both folders: 4 + 2 discordant pairs for FoAM, none for MT-ACT.
    seen = report["paired"]["baselines"]["mt_act"]["pooled"]["seen"]
    assert (seen["pairs"], seen["reference_only"], seen["baseline_only"]) == (30, 6, 0)
    claim = next(c for c in report["claims"] if (c["second"], c["group"]) == ("mt_act", "seen"))
    assert claim["comparison"]["p_value"] == mcnemar_exact(6, 0) and claim["verdict"] == "holds"
    assert report["study"]["eval"]["tasks"] == ["pick_left_red_block", "pick_left_purple_block", "open_top_drawer",
                                                "close_top_drawer"]
    assert [s["study"] for s in report["sources"]] == ["blocks", "drawers"] and report["not_evaluated"] == []

    written = write_combined_report(groups, tmp_path / "combined")
    assert json.loads(written.json.read_text()) == report
    markdown = written.markdown.read_text()
    assert "| foam | — | 90.0% [" in markdown and "| 80.0% [" in markdown  # block, then cabinet
    assert "specialists per group of scenarios, not one policy trained on every task" in markdown
    assert f"- `{groups[1]}`: study drawers, tasks open_top_drawer, close_top_drawer; evaluated foam, mt_act" in markdown
    assert "| open_top_drawer | cabinet | 6/10 60.0%" in markdown
    assert written.plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_policy_some_folder_lacks_stays_out_of_the_table(groups, tmp_path):
    other = _study(tmp_path / "green", ["close_top_drawer"], {"foam": {"close_top_drawer": 3}})  # no mt_act
    report = combine_report([groups[0], other])
    assert report["policies"]["mt_act"]["evaluated"] is False and report["not_evaluated"] == ["mt_act"]
    assert report["not_evaluated_in"] == {"mt_act": [str(other)]}
    assert report["paired"]["baselines"] == {}
    markdown = write_combined_report([groups[0], other], tmp_path / "c").markdown.read_text()
    assert f"Not in the table (not evaluated in every folder): mt_act (not in `{other}`)." in markdown


def test_combining_refuses_other_settings_shared_tasks_and_a_study_folder(groups, tmp_path, capsys):
    longer = _study(tmp_path / "longer", ["close_top_drawer"], {"foam": {"close_top_drawer": 1}}, steps=8)
    with pytest.raises(InputFileError, match=r"train.steps = 8 where the first has 4"):
        combine_report([groups[0], longer])
    again = _study(tmp_path / "again", ["open_top_drawer"], {"foam": {"open_top_drawer": 1}})
    with pytest.raises(InputFileError, match="evaluates open_top_drawer, as .*drawers/results/foam/results.json does"):
        combine_report([*groups, again])
    with pytest.raises(ValueError, match="at least two"):
        combine_report(groups[:1])
    before = sorted(p.name for p in groups[0].iterdir())
    assert main(["study", "combine", str(groups[0]), str(groups[1]), "--out", str(groups[0])]) == 2
    assert "is a study folder" in capsys.readouterr().err and sorted(p.name for p in groups[0].iterdir()) == before
    assert main(["study", "combine", str(groups[0]), str(longer), "--out", str(tmp_path / "x")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "differ in their tasks alone" in error and not (tmp_path / "x").exists()


def test_study_report_rebuilds_a_combined_folder_from_the_folders_it_names(groups, tmp_path):
    written = write_combined_report(groups, tmp_path / "combined")
    before = {path.name: path.read_bytes() for path in (written.json, written.markdown)}
    written.json.write_text(written.json.read_text().replace('"policies"', '"stale"', 1))
    written.markdown.unlink()
    stale = study_status(tmp_path / "combined")
    assert (stale["derived"], stale["state"], len(stale["sources"])) == ("combine", "stale", len(groups))
    assert main(["study", "report", str(tmp_path / "combined")]) == 0
    assert {path.name: path.read_bytes() for path in (written.json, written.markdown)} == before
    assert study_status(tmp_path / "combined")["state"] == "up to date"


COMBINED = REPO / "docs" / "results" / "study_cpu_combined"


def test_the_committed_whole_benchmark_table_is_what_its_three_studies_combine_to(tmp_path):
    # The three CPU studies together cover the benchmark: 82 seen tasks in five categories + 4 unseen.
    sources = [s["folder"] for s in json.loads((COMBINED / "report.json").read_text())["sources"]]
    report = combine_report([REPO / folder for folder in sources])
    counts = {category: entry["tasks"] for category, entry in report["policies"]["foam"]["categories"].items()}
    assert counts == {"dual_arm": 12, "block": 40, "cabinet": 14, "locker": 8, "others": 8, "unseen": 4}
    assert report["not_evaluated"] == []
    committed = json.loads((COMBINED / "report.json").read_text())
    assert combine_report([REPO / folder for folder in sources], sources) == committed
    # Each row's three trainings, one per group study, as each study's own report has them.
    trainings = committed["training_by_source"]["foam"]
    assert [t["folder"] for t in trainings] == sources and {t["steps"] for t in trainings} == {6000}
    for training in trainings:
        own = json.loads((REPO / training["folder"] / "report.json").read_text())["policies"]["foam"]["training"]
        assert {k: v for k, v in training.items() if k != "folder"} == own
    assert "| foam | `docs/results/study_cpu_objects` | 6000 × 16 |" in (COMBINED / "report.md").read_text()
