import pytest

import foam
from foam.sim.registry import get_task, select_tasks

EXPECTED = {"block": 40, "dual_arm": 12, "cabinet": 14, "locker": 8, "others": 8, "unseen": 4}


def test_task_counts_per_category():
    counts = {}
    for task in foam.tasks():
        counts[task.category] = counts.get(task.category, 0) + 1
    assert counts == EXPECTED


def test_names_and_instructions_are_unique_and_arms_valid():
    specs = foam.tasks()
    assert len({t.name for t in specs}) == len(specs)
    assert len({t.instruction for t in specs}) == len(specs)
    assert all(t.arms in ("left", "right", "both") for t in specs)
    assert get_task("pick_right_black_block").instruction == "Pick the right black block"
    assert get_task("close_bottom_drawer").instruction == "Close the cabinet bottom drawer"


def test_unknown_name_suggests_close_matches():
    with pytest.raises(ValueError, match="did you mean pick_left_red_block"):
        get_task("pick_left_rad_block")


def test_selectors():
    assert len(select_tasks(["all"])) == 82  # seen tasks only; unseen are opt-in
    assert {t.name for t in select_tasks(["open_drawer"])} == {"open_top_drawer", "open_middle_drawer",
                                                              "open_bottom_drawer"}
    assert len(select_tasks(["unseen", "cabinet"])) == 18


def test_gymnasium_ids_are_registered():
    import gymnasium

    env = gymnasium.make("foam/open_top_drawer", cameras=())
    assert env.unwrapped.task.name == "open_top_drawer"
    env.close()
