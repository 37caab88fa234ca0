import copy
import json
from pathlib import Path

import numpy as np
import pytest

from foam.report import (
    CATEGORIES,
    build_results,
    category_table,
    plot_category_bars,
    results_markdown,
    validate_results,
    wilson_interval,
    write_results,
)

TASK_CATEGORIES = {
    "transfer_left_red_block": "dual_arm",
    "pick_right_red_block": "block",
    "pick_left_blue_block": "block",
    "open_cabinet_top_drawer": "cabinet",
    "pick_left_purple_block": "unseen",
    "put_duck_into_pan": "others",  # in the registry but not evaluated below
}
OUTCOMES = {  # task -> successes out of 10
    "transfer_left_red_block": 5,
    "pick_right_red_block": 10,
    "pick_left_blue_block": 0,
    "open_cabinet_top_drawer": 7,
    "pick_left_purple_block": 1,
}
CONFIG = {"checkpoint": "runs/foam/checkpoints/last", "goal": "oracle", "agg_range": 100,
          "agg_lambda": 0.01, "seeds": [1000, 1009]}


def make_episodes(outcomes=OUTCOMES, trials=10):
    episodes = []
    for task, successes in outcomes.items():
        for i in reversed(range(trials)):  # unsorted on purpose
            episodes.append({"task": task, "seed": np.int64(1000 + i),
                             "success": np.bool_(i < successes), "steps": 450 - i,
                             "reason": "ok" if i < successes else "timeout"})
    return episodes


@pytest.fixture
def results():
    return build_results(make_episodes(), TASK_CATEGORIES, CONFIG)


@pytest.mark.parametrize(
    "successes,trials,low,high",
    [  # statsmodels proportion_confint(method="wilson"), z = 1.959964 (1.96 moves them < 1e-5)
        (0, 10, 0.0, 0.2775401),
        (10, 10, 0.7224599, 1.0),
        (5, 10, 0.2365931, 0.7634069),
        (1, 10, 0.0178762, 0.4041500),
        (0, 1, 0.0, 0.7934506),
    ],
)
def test_wilson_known_values(successes, trials, low, high):
    assert wilson_interval(successes, trials) == pytest.approx((low, high), abs=1e-4)


def test_wilson_z_and_bad_input():
    narrow, wide = wilson_interval(5, 10, z=1.0), wilson_interval(5, 10, z=2.576)
    assert wide[0] < narrow[0] < 0.5 < narrow[1] < wide[1]
    for successes, trials in [(0, 0), (-1, 10), (11, 10)]:
        with pytest.raises(ValueError):
            wilson_interval(successes, trials)


def test_results_shape(results):
    assert validate_results(results) == []
    assert list(results) == ["tasks", "categories", "overall", "config"]
    # Tasks in Table I's category order; only evaluated tasks appear.
    assert list(results["tasks"]) == ["transfer_left_red_block", "pick_left_blue_block",
                                      "pick_right_red_block", "open_cabinet_top_drawer",
                                      "pick_left_purple_block"]
    task = results["tasks"]["transfer_left_red_block"]
    assert task["category"] == "dual_arm"
    assert (task["trials"], task["successes"], task["success_rate"]) == (10, 5, 0.5)
    assert task["ci95"] == list(wilson_interval(5, 10))
    assert [e["seed"] for e in task["episodes"]] == list(range(1000, 1010))
    assert task["episodes"][0] == {"seed": 1000, "success": True, "steps": 450, "reason": "ok"}
    assert list(results["categories"]) == ["dual_arm", "block", "cabinet", "unseen"]
    assert results["categories"]["block"]["tasks"] == 2
    assert results["categories"]["block"]["success_rate"] == 0.5
    assert results["overall"]["seen"]["success_rate"] == pytest.approx((5 + 10 + 0 + 7) / 40)
    assert results["overall"]["unseen"]["success_rate"] == 0.1
    assert results["overall"]["all"]["tasks"] == 5
    assert results["config"]["seeds"] == [1000, 1009]
    # A JSON round trip keeps it valid (numpy values were converted).
    assert validate_results(json.loads(json.dumps(results))) == []


def test_summary_interval_equal_trials_is_pooled_wilson(results):
    block = results["categories"]["block"]
    assert (block["trials"], block["successes"]) == (20, 10)
    assert block["ci95"] == pytest.approx(list(wilson_interval(10, 20)), abs=1e-12)


def test_summary_with_unequal_trials_is_mean_over_tasks():
    episodes = [{"task": "pick_right_red_block", "seed": s, "success": s < 4} for s in range(4)]
    episodes += [{"task": "pick_left_blue_block", "seed": s, "success": s < 1} for s in range(12)]
    block = build_results(episodes, TASK_CATEGORIES, {})["categories"]["block"]
    # The pooled rate would be 5/16; Table I averages tasks, so (1 + 1/12) / 2.
    assert block["success_rate"] == pytest.approx((1 + 1 / 12) / 2)
    low, high = block["ci95"]
    assert low < block["success_rate"] < high


@pytest.mark.parametrize(
    "episodes,match",
    [
        ([{"task": "no_such_task", "seed": 0, "success": True}], "no category"),
        ([{"task": "pick_right_red_block", "seed": 0}], "lacks"),
        ([{"task": "pick_right_red_block", "seed": 0, "success": 1}], "bool success"),
        ([{"task": "pick_right_red_block", "seed": 0, "success": True}] * 2, "repeated seeds"),
    ],
)
def test_build_rejects_bad_episodes(episodes, match):
    with pytest.raises(ValueError, match=match):
        build_results(episodes, TASK_CATEGORIES, {})


def test_build_rejects_unknown_category():
    with pytest.raises(ValueError, match="not one of"):
        build_results([{"task": "t", "seed": 0, "success": True}], {"t": "kitchen"}, {})


def _broken(results, edit):
    broken = copy.deepcopy(results)
    edit(broken)
    return validate_results(broken)


@pytest.mark.parametrize(
    "edit,expected",
    [
        (lambda r: r["tasks"]["pick_right_red_block"].pop("ci95"),
         "tasks.pick_right_red_block: missing field 'ci95'"),
        (lambda r: r.pop("config"), "missing top-level field 'config'"),
        (lambda r: r["tasks"]["pick_right_red_block"]["episodes"][0].pop("seed"),
         "episodes[0] must be an object with seed and success"),
        (lambda r: r["tasks"]["pick_right_red_block"].update(successes=9),
         "successes is 9 but 10 episodes succeeded"),
        (lambda r: r["tasks"]["pick_right_red_block"].update(trials=11),
         "trials is 11 but there are 10 episodes"),
        (lambda r: r["tasks"]["pick_right_red_block"].update(ci95=[0.5, 1.0]),
         "is not the Wilson interval"),
        (lambda r: r["tasks"]["pick_right_red_block"].update(category="kitchen"),
         "category 'kitchen' is not one of"),
        (lambda r: r["categories"]["block"].update(success_rate=0.6),
         "categories.block.success_rate is 0.6"),
        (lambda r: r["categories"].pop("cabinet"), "categories.cabinet: missing"),
        (lambda r: r["overall"].pop("seen"), "overall.seen: missing"),
        (lambda r: r["overall"]["all"].pop("ci95"), "overall.all: missing field 'ci95'"),
        (lambda r: r["categories"].update(locker=r["categories"]["block"]),
         "categories.locker: no tasks of this group"),
        (lambda r: r["config"].update(checkpoint=Path("x")), "not JSON-serialisable"),
        (lambda r: r.update(tasks={}), "tasks must be a non-empty object"),
    ],
)
def test_validate_catches_problems(results, edit, expected):
    problems = _broken(results, edit)
    assert any(expected in problem for problem in problems), problems


def test_validate_never_raises_on_garbage():
    for garbage in [None, [], {"tasks": 3}, {"tasks": {"a": {"episodes": "x"}}},
                    {"tasks": {"a": dict.fromkeys(
                        ["category", "trials", "successes", "success_rate", "ci95",
                         "episodes"])}}]:
        assert validate_results(garbage)


def test_markdown_table_one_layout(results):
    text = results_markdown(results)
    lines = text.splitlines()
    header = next(line for line in lines if line.startswith("| policy |"))
    columns = [cell.strip() for cell in header.strip("|").split("|")]
    assert columns == ["policy", "dual_arm", "block", "cabinet", "locker", "others",
                       "seen avg", "unseen"]
    row = [cell.strip() for cell in lines[lines.index(header) + 2].strip("|").split("|")]
    assert row[0] == CONFIG["checkpoint"]
    assert row[1] == "50.0% [23.7–76.3]"
    assert row[4] == row[5] == "—"  # no locker or others task evaluated
    assert row[7] == "10.0% [1.8–40.4]"
    # Per-task table and the config follow.
    assert "| pick_left_blue_block | block | 0.0% | [0.0–27.8] | 0 / 10 |" in lines
    assert '"agg_lambda": 0.01' in text


def test_category_table_one_row_per_policy(results):
    other = build_results(make_episodes({"pick_right_red_block": 3}), TASK_CATEGORIES, {})
    table = category_table({"foam": results, "mt_act": other}).splitlines()
    assert [line.split("|")[1].strip() for line in table[2:]] == ["foam", "mt_act"]
    assert table[3].count("—") == 5  # only the block column and the seen average are filled


def test_plot_category_bars(results, tmp_path):
    path = plot_category_bars(results, tmp_path / "categories.png")
    data = path.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 1000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["categories.png"]


def test_write_results(results, tmp_path):
    json_path, md_path = write_results(results, tmp_path / "eval")
    assert json.loads(json_path.read_text()) == results
    assert md_path.read_text() == results_markdown(results)
    assert sorted(p.name for p in json_path.parent.iterdir()) == ["results.json", "results.md"]


def test_written_files_get_the_permissions_of_a_plain_write(results, tmp_path):
    # The temporary file behind an atomic write is 0600; renamed as it is, a results file or a
    # plot would be unreadable to the group and other users.
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    json_path, md_path = write_results(results, tmp_path / "eval")
    png = plot_category_bars(results, tmp_path / "categories.png")
    for path in (json_path, md_path, png):
        assert path.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777


def test_write_results_stem(results, tmp_path):
    json_path, md_path = write_results(results, tmp_path, stem="results_snatch")
    assert (json_path.name, md_path.name) == ("results_snatch.json", "results_snatch.md")
    with pytest.raises(ValueError, match="plain file name"):
        write_results(results, tmp_path, stem="sub/results")


def test_write_results_refuses_invalid(results, tmp_path):
    results["tasks"]["pick_right_red_block"]["successes"] = 3
    with pytest.raises(ValueError, match="successes is 3"):
        write_results(results, tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_categories_constant_matches_spec():
    assert CATEGORIES == ("dual_arm", "block", "cabinet", "locker", "others", "unseen")
