"""Recording: success filtering, bounded retries, worker-independent output, crash safety, resume."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from foam.data.episode import check_dir, read_episode, validate_episode
from foam.data.record import RecordError, episode_path, record

TASK = "pick_left_red_block"
FAST = dict(image_size=(24, 32), max_steps=230, progress=False)


def _arrays(folder: Path) -> dict:
    out = {}
    for path in sorted(folder.glob("*.hdf5")):
        episode = read_episode(path)
        out[path.name] = (episode.seed, episode.qpos, episode.action, episode.images["head"], episode.goal_image)
    return out


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys() and a
    for name in a:
        assert a[name][0] == b[name][0], name
        for x, y in zip(a[name][1:], b[name][1:]):
            np.testing.assert_array_equal(x, y)


def test_one_and_two_workers_write_identical_episodes(tmp_path):
    record([TASK], 2, tmp_path / "w1", workers=1, **FAST)
    record([TASK], 2, tmp_path / "w2", workers=2, **FAST)
    _assert_same(_arrays(tmp_path / "w1"), _arrays(tmp_path / "w2"))
    report = check_dir(tmp_path / "w1")
    assert report.ok, report.summary()
    episode = read_episode(next((tmp_path / "w1").glob("*.hdf5")))
    assert episode.task == TASK and episode.instruction == "Pick the left red block"
    assert episode.qpos.shape == (230, 14) and episode.images["head"].shape == (230, 24, 32, 3)


def test_rerun_skips_finished_files(tmp_path):
    first = record([TASK], 1, tmp_path, **FAST)
    before = (tmp_path / f"{TASK}_ep00000.hdf5").stat().st_mtime_ns
    second = record([TASK], 2, tmp_path, **FAST)
    assert (first.written, second.written, second.skipped) == (1, 1, 1)
    assert (tmp_path / f"{TASK}_ep00000.hdf5").stat().st_mtime_ns == before


def test_collapsing_expert_fails_naming_task_and_rate(tmp_path):
    # An unreachable lift height makes every attempt fail: the recorder must stop, not loop.
    with pytest.raises(RecordError, match=rf"task {TASK}: .* 0/3 = 0%"):
        record([TASK], 1, tmp_path, max_attempts=3, options={"lift_height": 1.0}, **FAST)
    assert not list(tmp_path.glob("*.hdf5"))


def test_killed_recording_leaves_no_whole_looking_file_and_resume_completes(tmp_path):
    command = [sys.executable, "-m", "foam", "record", TASK, "--episodes", "3", "--out", str(tmp_path / "killed"),
               "--size", "24x32"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    killed_dir = tmp_path / "killed"
    # Kill while a temp file is being written (after at least one finished episode). Not the last
    # episode's: its rename can land between seeing the temp and the kill, leaving all 3 finished.
    last = f".{episode_path(killed_dir, TASK, 2).name}."
    while time.time() < deadline and process.poll() is None:
        temps = [t for t in killed_dir.glob(".*.tmp") if not t.name.startswith(last)] if killed_dir.exists() else []
        if temps and list(killed_dir.glob("*.hdf5")):
            break
        time.sleep(0.002)
    process.send_signal(signal.SIGKILL)
    process.wait()
    for temp in killed_dir.glob(".*"):
        assert validate_episode(temp), f"{temp} must not validate as an episode"
    finished = list(killed_dir.glob("*.hdf5"))
    assert 1 <= len(finished) < 3
    assert all(not validate_episode(path) for path in finished)
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    report = check_dir(killed_dir)
    assert report.ok and len(list(killed_dir.glob("*.hdf5"))) == 3
    clean = tmp_path / "clean"
    subprocess.run(command[:-4] + ["--out", str(clean), "--size", "24x32"], env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _assert_same(_arrays(killed_dir), _arrays(clean))


def test_record_option_reaches_the_scene_and_the_metadata(tmp_path):
    from foam.cli import main
    from foam.sim.scenarios.pick_blocks import block_name

    out = tmp_path / "shuffled"
    assert main(["record", TASK, "--episodes", "3", "--out", str(out), "--size", "24x32",
                 "--option", "shuffle_colours=true", "--option", "lift_height=0.05"]) == 0
    episodes = [read_episode(path) for path in sorted(out.glob("*.hdf5"))]
    assert [e.extras["scenario_options"] for e in episodes] == ['{"lift_height": 0.05, "shuffle_colours": true}'] * 3
    # The fixed layout keeps red and blue on the same side of each cluster (ys above yellow's
    # and green's); shuffled, which two colours share a side changes from episode to episode.
    import foam

    env = foam.make(TASK, image_size=(24, 32))

    def colours_on_the_high_side():
        y = {c: env.unwrapped.sim.body_pos(block_name("left", c))[1] for c in ("red", "yellow", "blue", "green")}
        return frozenset(sorted(y, key=y.get)[2:])

    pairs = []
    for episode in episodes:
        env.reset(options={"initial_state": episode.initial_state})
        pairs.append(colours_on_the_high_side())
    assert len(set(pairs)) > 1, pairs
    env.reset(seed=0)
    assert colours_on_the_high_side() == {"red", "blue"}  # default layout, for contrast


def test_record_refuses_an_unknown_option_before_writing(tmp_path, capsys):
    from foam.cli import main

    assert main(["record", TASK, "--episodes", "1", "--out", str(tmp_path / "x"), "--size", "24x32",
                 "--option", "shuffle_colors=true"]) == 2
    error = capsys.readouterr().err
    assert "bad option for scenario 'pick_blocks'" in error and "shuffle_colours" in error and error.count("\n") == 1
    assert not (tmp_path / "x").exists()
    assert main(["record", TASK, "--episodes", "1", "--out", str(tmp_path / "x"), "--option", "shuffle"]) == 2
    assert "--option 'shuffle' is not KEY=VALUE" in capsys.readouterr().err


def test_execution_noise_is_smooth_seeded_and_leaves_grippers_alone():
    from foam.data.record import ExecutionNoise
    from foam.sim.rollout import ARM_JOINTS

    assert ExecutionNoise().perturber(0) is None
    noise = ExecutionNoise(std=0.02, steps=10)
    perturb, again = noise.perturber(5), noise.perturber(5)
    action = np.linspace(-1, 1, 14).astype(np.float32)
    offsets = np.stack([perturb(action) - action for _ in range(20000)])
    np.testing.assert_array_equal(offsets[:50], np.stack([again(action) - action for _ in range(50)]))
    grippers = np.setdiff1d(np.arange(14), ARM_JOINTS)
    assert np.all(offsets[:, grippers] == 0)
    arm = offsets[:, ARM_JOINTS]
    assert np.allclose(arm.std(axis=0), 0.02, rtol=0.15)
    lag1 = np.mean([np.corrcoef(arm[:-1, j], arm[1:, j])[0, 1] for j in range(arm.shape[1])])
    assert abs(lag1 - np.exp(-1 / 10)) < 0.02
    assert not np.allclose(offsets[:50], np.stack([noise.perturber(6)(action) - action for _ in range(50)]))
    with pytest.raises(ValueError, match="std >= 0"):
        ExecutionNoise(std=-0.1)


def test_execution_noise_moves_the_robot_but_keeps_the_experts_labels(tmp_path):
    from foam.data.record import ExecutionNoise
    from foam.sim.rollout import ARM_JOINTS

    record([TASK], 1, tmp_path / "clean", **FAST)
    record([TASK], 1, tmp_path / "noisy", execution_noise=ExecutionNoise(0.02, 10), **FAST)
    clean, noisy = (read_episode(tmp_path / name / f"{TASK}_ep00000.hdf5") for name in ("clean", "noisy"))
    assert clean.seed == noisy.seed  # the same initial state, so the same plan
    # The expert follows its plan from the initial state: its labels do not depend on where the
    # noise pushed the arm, and lead back to the plan from there.
    np.testing.assert_array_equal(clean.action, noisy.action)
    drift = np.abs(noisy.qpos[:, ARM_JOINTS] - clean.qpos[:, ARM_JOINTS]).max()
    assert 0.01 < drift < 0.2, drift
    assert noisy.extras["execution_noise_std"] == 0.02 and noisy.extras["execution_noise_steps"] == 10
    assert "execution_noise_std" not in clean.extras


def test_record_refuses_negative_execution_noise(tmp_path, capsys):
    from foam.cli import main

    assert main(["record", TASK, "--episodes", "1", "--out", str(tmp_path / "x"), "--execution-noise", "-0.1"]) == 2
    error = capsys.readouterr().err
    assert "execution noise needs std >= 0" in error and error.count("\n") == 1
    assert not (tmp_path / "x").exists()
