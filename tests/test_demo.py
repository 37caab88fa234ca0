"""The whole path in one small run: record → train → evaluate (what `make demo` does, shrunk)."""

import json

from foam.demo import run_demo
from foam.report import validate_results


def test_quick_demo_runs_end_to_end(tmp_path, capsys):
    run_demo(tmp_path, quick=True)
    printed = capsys.readouterr().out
    results = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert validate_results(results) == []
    assert results["tasks"]["open_top_drawer"]["trials"] == 1
    assert list((tmp_path / "eval").rglob("*.mp4"))
    assert "| policy | dual_arm | block | cabinet" in printed and "demo finished" in printed
    assert (tmp_path / "run" / "train_log.jsonl").read_text().strip()
