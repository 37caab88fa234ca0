import json
import subprocess
import sys

import imageio.v3 as iio

from foam.cli import main


def test_tasks_json(capsys):
    assert main(["tasks", "--json"]) == 0
    tasks = json.loads(capsys.readouterr().out)
    assert len(tasks) == 86
    categories = [task["category"] for task in tasks]
    assert {c: categories.count(c) for c in set(categories)} == {
        "dual_arm": 12, "block": 40, "cabinet": 14, "locker": 8, "others": 8, "unseen": 4}
    assert len({task["instruction"] for task in tasks}) == 86
    assert {"name", "scenario", "category", "arms", "instruction"} <= set(tasks[0])


def test_render_writes_png(tmp_path, capsys):
    out = tmp_path / "scene.png"
    assert main(["render", "open_top_drawer", "--seed", "2", "--out", str(out), "--size", "60x80"]) == 0
    assert iio.imread(out).shape == (60, 80, 3)
    assert str(out) in capsys.readouterr().out


def test_expert_json(capsys):
    assert main(["expert", "close_top_drawer", "--episodes", "2", "--seed", "1000", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[0])
    assert result["task"] == "close_top_drawer" and result["episodes"] == 2
    assert result["successes"] == round(result["success_rate"] * 2)


def test_bad_input_is_one_line_and_nonzero(tmp_path):
    run = subprocess.run([sys.executable, "-m", "foam", "render", "open_tpo_drawer", "--out", str(tmp_path / "x.png")],
                         capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and "did you mean open_top_drawer" in run.stderr
    assert not (tmp_path / "x.png").exists()
    run = subprocess.run([sys.executable, "-m", "foam", "data", "check", str(tmp_path)], capture_output=True, text=True)
    assert run.returncode != 0


def test_import_foam_is_light():
    code = "import sys, foam; foam.tasks(); print(any(m.startswith(('torch', 'diffusers')) for m in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "False"


def test_train_flags_reach_the_config(monkeypatch, capsys, tmp_path):
    import foam.train

    seen = []

    class Result:
        process_index = 0

        def summary(self):
            return "trained it"

    monkeypatch.setattr(foam.train, "train", lambda config: seen.append(config) or Result())
    argv = ["train", "--policy", "foam", "--data", str(tmp_path), "--out", str(tmp_path / "run"),
            "--preset", "cpu", "--steps", "30", "--grad-accum", "2", "--backbone-lr", "3e-6",
            "--schedule", "cosine", "--warmup-steps", "5", "--grad-clip-norm", "1.5",
            "--eval-every", "10", "--val-fraction", "0.2", "--cpu", "--mixed-precision", "bf16"]
    assert main(argv) == 0
    config = seen[0]
    assert (config.gradient_accumulation_steps, config.backbone_lr, config.schedule) == (2, 3e-6, "cosine")
    assert (config.warmup_steps, config.grad_clip_norm, config.eval_every) == (5, 1.5, 10)
    assert (config.val_fraction, config.cpu, config.mixed_precision, config.steps) == (0.2, True, "bf16", 30)
    assert config.step_in_backward is None
    assert capsys.readouterr().out.strip() == "trained it"
    argv[argv.index("--grad-accum") + 1] = "1"
    argv.remove("--grad-clip-norm")
    argv.remove("1.5")
    assert main([*argv, "--no-step-in-backward"]) == 0 and seen[1].step_in_backward is False
    assert main([*argv, "--step-in-backward"]) == 0 and seen[2].step_in_backward is True


def test_missing_optional_dependency_is_one_line(monkeypatch, capsys, tmp_path):
    import foam.train

    def train(config):
        raise ImportError("--wandb needs Weights & Biases: pip install wandb")

    monkeypatch.setattr(foam.train, "train", train)
    argv = ["train", "--policy", "foam", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--wandb"]
    assert main(argv) == 2
    assert capsys.readouterr().err.strip() == "foam train: error: --wandb needs Weights & Biases: pip install wandb"
