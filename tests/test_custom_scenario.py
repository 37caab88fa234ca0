"""docs/custom_scenario.md's own example: extracted from the page, registered three ways, run,
recorded; bad plugins fail with one line."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import foam
from foam.data.episode import check_dir
from foam.data.record import record
from foam.sim.registry import ENV_VAR, get_scenario, unregister_scenario

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "custom_scenario.md"
TASKS = {"stack_red_on_blue_left", "stack_red_on_blue_right"}


@pytest.fixture
def example(tmp_path, monkeypatch):
    """The guide's module, written where a user would keep it (outside the package)."""
    match = re.search(r"<!-- example: (\S+) -->\n```python\n(.*?)```", GUIDE.read_text(), re.S)
    assert match, "the guide must hold its example module after an '<!-- example: NAME.py -->' marker"
    path = tmp_path / match.group(1)
    path.write_text(match.group(2))
    monkeypatch.delenv(ENV_VAR, raising=False)
    yield path
    if "stack_blocks" in {s.name for s in foam.sim.registry.scenarios()}:
        unregister_scenario("stack_blocks")
    assert "stack_blocks" not in {s.name for s in foam.sim.registry.scenarios()}


def test_register_and_record_the_guides_example(example, tmp_path):
    specs = foam.register_scenario(str(example))
    assert {t.name for t in specs} == TASKS
    assert os.environ[ENV_VAR] == str(example), "spawned workers must see it too"
    assert {t.name for t in foam.select_tasks(["stack_blocks"])} == TASKS
    env = foam.make("stack_red_on_blue_right", cameras=())
    assert env.unwrapped.task.instruction == "Use the right arm to stack the red cube on the blue cube"
    summary = record(["stack_red_on_blue_left"], 1, tmp_path / "data", seed=1000, image_size=(60, 80), progress=False)
    assert summary.written == 1 and summary.successes["stack_red_on_blue_left"] == 1
    report = check_dir(tmp_path / "data")
    assert report.ok and len(report.checked) == 1, report


def test_a_scenario_object_and_its_clashes(example):
    foam.register_scenario(str(example))
    scenario = get_scenario("stack_blocks")
    unregister_scenario("stack_blocks")
    assert "stack_red_on_blue_left" not in {t.name for t in foam.tasks()}
    foam.register_scenario(scenario)
    assert ENV_VAR not in os.environ, "a Scenario object stays in this process"
    import gymnasium

    assert "foam/stack_red_on_blue_left" in gymnasium.registry
    import dataclasses

    with pytest.raises(ValueError, match="a scenario named 'pick_blocks' already exists"):
        foam.register_scenario(dataclasses.replace(scenario, name="pick_blocks"))
    twin = dataclasses.replace(scenario, name="stack_blocks_twin")
    with pytest.raises(RuntimeError, match="stack_red_on_blue_left.*defined twice"):
        foam.register_scenario(twin)
    assert "stack_blocks_twin" not in {s.name for s in foam.sim.registry.scenarios()}, "a failed one is rolled back"


def _cli(*args, env_var):
    env = dict(os.environ, **{ENV_VAR: env_var})
    return subprocess.run([sys.executable, "-m", "foam", *args], capture_output=True, text=True, env=env, timeout=120)


def test_the_cli_sees_it_through_the_environment(example):
    result = _cli("tasks", "others", "--json", env_var=str(example))
    assert result.returncode == 0, result.stderr
    assert TASKS <= {t["name"] for t in json.loads(result.stdout)}


def test_a_broken_plugin_fails_with_one_line(tmp_path):
    result = _cli("tasks", env_var=str(tmp_path / "missing.py"))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot load scenario module" in lines[0] and ENV_VAR in lines[0], result.stderr
    empty = tmp_path / "empty.py"
    empty.write_text("X = 1\n")
    result = _cli("tasks", env_var=str(empty))
    assert result.returncode == 2 and "gives no Scenario" in result.stderr.strip().splitlines()[-1]
