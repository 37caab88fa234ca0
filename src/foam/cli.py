"""The `foam` command line. Each subcommand parses, calls one library function, prints."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from foam.policy.config import PRESETS


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


def parse_size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} is not HxW, e.g. 480x640") from None
    if height <= 0 or width <= 0:
        raise argparse.ArgumentTypeError(f"size {text!r} must be positive")
    return height, width


def _atomic_png(path: Path, image) -> None:
    import imageio.v3 as iio

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    iio.imwrite(tmp, image, extension=".png")
    os.replace(tmp, path)


def cmd_tasks(args: argparse.Namespace) -> None:
    import foam

    specs = foam.select_tasks(args.select) if args.select else foam.tasks()
    if args.json:
        print(json.dumps([t.to_dict() for t in specs]))
        return
    width = max(len(t.name) for t in specs)
    for t in specs:
        print(f"{t.name:<{width}}  {t.category:<8} {t.arms:<5}  {t.instruction}")
    print(f"{len(specs)} tasks", file=sys.stderr)


def cmd_render(args: argparse.Namespace) -> None:
    import dataclasses

    import foam
    from foam.sim.registry import get_scenario

    task = foam.get_task(args.task)
    scene = dataclasses.replace(get_scenario(task.scenario).scene, shadows=args.shadows)
    env = foam.make(args.task, image_size=args.size, cameras=(args.camera,), scene=scene)
    observation, _ = env.reset(seed=args.seed)
    out = Path(args.out)
    _atomic_png(out, observation["images"][args.camera])
    env.close()
    print(f"wrote {out}")


def cmd_expert(args: argparse.Namespace) -> None:
    from tqdm import tqdm

    from foam.sim.registry import select_tasks
    from foam.sim.rollout import expert_report

    tasks = select_tasks(args.task)
    reports = []
    with tqdm(total=len(tasks) * args.episodes, desc="expert", unit="ep", disable=args.json or None,
              file=sys.stderr) as bar:
        for task in tasks:
            bar.set_postfix_str(task.name)
            reports.append(expert_report(task.name, args.episodes, args.seed, args.workers, progress=bar.update))
    if args.json:
        for report in reports:
            print(json.dumps(report.summary() | {"max_tracking_error": report.max_tracking_error,
                                                 "rms_tracking_error": report.rms_tracking_error}))
        return
    width = max(len(r.task) for r in reports)
    print(f"{'task':<{width}}  success  rate    max err  rms err (rad)")
    for r in reports:
        print(f"{r.task:<{width}}  {r.successes:>3}/{r.episodes:<3}  {r.success_rate:6.1%}  "
              f"{r.max_tracking_error:7.3f}  {r.rms_tracking_error:7.4f}")
        for failure in r.failures[:3]:
            print(f"    seed {failure['seed']}: {failure['reason']}")


def cmd_record(args: argparse.Namespace) -> None:
    from foam.data.record import ExecutionNoise, record
    from foam.sim.registry import select_tasks

    tasks = [t.name for t in select_tasks(args.task)]
    options = dict(_key_value(item, "--option", "shuffle_colours=true") for item in args.option)
    summary = record(tasks, args.episodes, args.out, seed=args.seed, image_size=args.size,
                     cameras=tuple(args.cameras.split(",")), workers=args.workers, max_attempts=args.max_attempts,
                     options=options, codec=args.codec,
                     execution_noise=ExecutionNoise(args.execution_noise, args.noise_steps))
    if args.json:
        print(json.dumps(summary.to_dict()))
        return
    print(f"wrote {summary.written} episodes to {summary.out} ({summary.skipped} already there) "
          f"in {summary.seconds:.0f} s")
    for task in tasks:
        print(f"  {task}: {summary.successes[task]} successes in {summary.attempts[task]} attempts")


def cmd_data_check(args: argparse.Namespace) -> int:
    from foam.data.episode import check_dir

    report = check_dir(args.dir, deep=args.deep)
    print(json.dumps(report.to_dict()) if args.json else report.summary())
    return 0 if report.ok else 1


def cmd_data_view(args: argparse.Namespace) -> None:
    from foam.data.view import view_episode

    view = view_episode(args.file, args.out)
    print(f"wrote {view.video}\nwrote {view.plot}")


def cmd_data_export(args: argparse.Namespace) -> None:
    from foam.data.export import export_lerobot

    result = export_lerobot(args.dir, args.out, vcodec=args.vcodec, overwrite=args.overwrite)
    print(f"wrote {result.root} ({result.episodes} episodes, {result.frames} frames, {result.tasks} tasks)")


def cmd_data_import(args: argparse.Namespace) -> None:
    from foam.data.import_lerobot import import_lerobot, parse_cameras

    result = import_lerobot(args.src, args.out, state_key=args.state_key, action_key=args.action_key,
                            velocity_key=args.velocity_key,
                            cameras=None if args.cameras is None else parse_cameras(args.cameras),
                            codec=args.codec, overwrite=args.overwrite)
    print(result.summary())


def cmd_policy_info(args: argparse.Namespace) -> None:
    from foam.policy import policy_info

    info = policy_info(args.policy, args.preset)
    if args.json:
        print(json.dumps(info))
        return
    print(f"{info['policy']} ({info['preset']} preset): {info['trainable_params'] / 1e6:.2f} M trainable in training, "
          f"{info['inference_params'] / 1e6:.2f} M at inference")


def _key_value(item: str, flag: str, example: str) -> tuple[str, Any]:
    """``KEY=VALUE`` with a JSON value (numbers, true/false, lists, null); not JSON: a string."""
    key, sep, text = item.partition("=")
    if not sep or not key:
        raise UsageError(f"{flag} {item!r} is not KEY=VALUE, e.g. {flag} {example}")
    try:
        return key, json.loads(text)
    except json.JSONDecodeError:
        return key, text


def parse_overrides(items: list[str]) -> dict:
    """``["image_shift=4", "features.crop=[0.2,0.1,0.6,0.8]"]`` -> PolicyConfig overrides.

    ``features.X`` sets a PolicyFeatures field.
    """
    overrides: dict = {}
    for item in items:
        key, value = _key_value(item, "--set", "image_shift=4")
        target = overrides
        *parents, name = key.split(".")
        if parents not in ([], ["features"]):
            raise UsageError(f"--set {item!r}: only PolicyConfig fields and features.FIELD can be set")
        for parent in parents:
            target = target.setdefault(parent, {})
        target[name] = value
    return overrides


def cmd_train(args: argparse.Namespace) -> None:
    from foam.train import TrainConfig, train

    config = TrainConfig(policy=args.policy, data=args.data, out=args.out, preset=args.preset, steps=args.steps,
                         batch_size=args.batch_size, gradient_accumulation_steps=args.grad_accum, lr=args.lr,
                         backbone_lr=args.backbone_lr, schedule=args.schedule, warmup_steps=args.warmup_steps,
                         grad_clip_norm=args.grad_clip_norm, step_in_backward=args.step_in_backward,
                         log_every=args.log_every, save_every=args.save_every,
                         eval_every=args.eval_every, seed=args.seed, split_seed=args.split_seed,
                         val_fraction=args.val_fraction,
                         num_workers=args.num_workers, mixed_precision=args.mixed_precision, resume=args.resume,
                         wandb=args.wandb, cpu=args.cpu, keep_last=args.keep_last,
                         goal_source=args.goal_source,
                         policy_overrides=parse_overrides(args.set))
    result = train(config)
    if result.process_index == 0:  # one report per DDP run
        print(json.dumps(result.to_dict()) if args.json else result.summary())


def cmd_eval(args: argparse.Namespace) -> None:
    from foam.evaluate import evaluate
    from foam.sim.registry import select_tasks

    tasks = [t.name for t in select_tasks(args.tasks)]
    evaluation = evaluate(args.checkpoint, tasks, args.trials, args.out, goal=args.goal, agg_range=args.agg_range,
                          agg_lambda=args.agg_lambda, query_every=args.query_every, seed=args.seed,
                          workers=args.workers, videos=args.videos, disturbance=args.disturbance, bf16=args.bf16,
                          goal_source=args.goal_source, max_steps=args.max_steps, render_size=args.render_size)
    print(json.dumps(evaluation.results) if args.json else evaluation.summary())


def parse_box(text: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 6:
        raise argparse.ArgumentTypeError(f"box {text!r} is not x0,y0,z0,x1,y1,z1 in metres")
    return (values[0], values[1], values[2]), (values[3], values[4], values[5])


def cmd_deploy(args: argparse.Namespace) -> int:
    from foam.robot.deploy import DeployConfig, deploy
    from foam.robot.safety import SafetyConfig

    safety = SafetyConfig(max_joint_speed=args.max_joint_speed, workspace=args.workspace,
                          stale_after_s=args.stale_after, max_overruns=args.max_overruns)
    config = DeployConfig(hz=args.hz, max_steps=args.max_steps, safety=safety,
                          record=None if args.record is None else Path(args.record), home_first=args.home)
    result = deploy(args.checkpoint, args.robot, instruction=args.instruction, config=config,
                    goal_image=args.goal_image, goal=args.goal, cameras=args.camera, seed=args.seed,
                    agg_range=args.agg_range, agg_lambda=args.agg_lambda, query_every=args.query_every)
    print(json.dumps(result.to_dict()) if args.json else result.summary())
    return {"max_steps": 0, "safety": 1, "signal": 130}[result.ending]


def cmd_study_run(args: argparse.Namespace) -> None:
    from foam.study import run_study

    print(run_study(args.study, args.out, policies=args.policies, record_only=args.record_only,
                    drop_cache=args.drop_cache).summary())


def cmd_study_status(args: argparse.Namespace) -> None:
    from foam.study import format_status, study_status

    status = study_status(args.dir)
    print(json.dumps(status) if args.json else format_status(status))


def cmd_study_report(args: argparse.Namespace) -> None:
    from foam.study import rebuild_report

    report = rebuild_report(args.dir)
    print(json.dumps(report.report) if args.json else report.summary())


def cmd_study_pool(args: argparse.Namespace) -> None:
    from foam.study.seeds import write_pooled_report

    report = write_pooled_report(args.dirs, args.out)
    print(json.dumps(report.report) if args.json else report.summary())


def cmd_study_combine(args: argparse.Namespace) -> None:
    from foam.study.combine import write_combined_report

    report = write_combined_report(args.dirs, args.out)
    print(json.dumps(report.report) if args.json else report.summary())


def cmd_demo(args: argparse.Namespace) -> None:
    from foam.demo import run_demo

    run_demo(Path(args.out), quick=args.quick)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="foam", description="FoAM benchmark, data, policies and evaluation.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("tasks", help="list the tasks")
    p.add_argument("select", nargs="*", help="task, scenario or category names, or 'all' (default: every task)")
    p.add_argument("--json", action="store_true", help="print one JSON list")
    p.set_defaults(func=cmd_tasks)

    p = sub.add_parser("render", help="image of a task's initial scene")
    p.add_argument("task")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--size", type=parse_size, default=(480, 640), help="HxW (default 480x640)")
    p.add_argument("--camera", default="head")
    p.add_argument("--shadows", action="store_true", help="cast shadows (slow on software renderers)")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("expert", help="roll out the scripted expert and report its success rate")
    p.add_argument("task", nargs="+", help="task, scenario or category names, or 'all'")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0, help="first seed; episodes use seed, seed+1, ...")
    p.add_argument("--workers", type=int, default=1, help="parallel processes")
    p.add_argument("--json", action="store_true", help="one JSON object per task")
    p.set_defaults(func=cmd_expert)

    p = sub.add_parser("record", help="record success-filtered expert episodes")
    p.add_argument("task", nargs="+", help="task, scenario or category names, or 'all'")
    p.add_argument("--episodes", type=int, required=True, help="episodes per task")
    p.add_argument("--out", required=True, help="folder for the .hdf5 files")
    p.add_argument("--seed", type=int, default=0, help="base seed (episode i tries seed+i first)")
    p.add_argument("--size", type=parse_size, default=(480, 640), help="camera HxW (default 480x640)")
    p.add_argument("--cameras", default="head", help="comma-separated cameras (default head)")
    p.add_argument("--workers", type=int, default=1, help="parallel processes")
    p.add_argument("--max-attempts", type=int, default=10, help="expert tries per episode before failing")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario option for every task (JSON value), repeatable: "
                        "--option shuffle_colours=true; kept in each episode's metadata")
    p.add_argument("--codec", default="zstd", choices=["zstd", "gzip"],
                   help="image compression: zstd (fast; plain h5py needs `import hdf5plugin`) or gzip (portable)")
    p.add_argument("--execution-noise", type=float, default=0.0, metavar="RAD",
                   help="recovery data: execute the expert's arm targets plus smooth noise of this std and "
                        "record its clean targets as the labels (default 0: off)")
    p.add_argument("--noise-steps", type=float, default=10.0, metavar="N",
                   help="correlation time of --execution-noise in control steps (default 10)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_record)

    data = sub.add_parser("data", help="episode files: check, view, export, import").add_subparsers(
        dest="data_command", required=True)
    p = data.add_parser("check", help="validate every episode file; exit 1 naming each bad file")
    p.add_argument("dir")
    p.add_argument("--deep", action="store_true", help="also read every frame (checksums)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_data_check)
    p = data.add_parser("view", help="mp4 of an episode's cameras and a PNG of its joint trajectories")
    p.add_argument("file")
    p.add_argument("--out", default=".", help="folder to write into")
    p.set_defaults(func=cmd_data_view)
    p = data.add_parser("export-lerobot", help="write the episodes as a LeRobotDataset v3 folder")
    p.add_argument("dir")
    p.add_argument("out")
    p.add_argument("--vcodec", default="h264", choices=["h264", "libsvtav1"])
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_data_export)
    p = data.add_parser("import-lerobot", help="read a LeRobotDataset v3 folder into episode files")
    p.add_argument("src", help="the LeRobot dataset folder (meta/info.json, data/, videos/)")
    p.add_argument("out", help="folder for the .hdf5 episodes")
    p.add_argument("--state-key", default="observation.state", help="the feature that becomes qpos")
    p.add_argument("--action-key", default="action", help="the feature that becomes the action")
    p.add_argument("--velocity-key", default=None,
                   help="the feature that becomes qvel (default: observation.velocity, else finite differences)")
    p.add_argument("--cameras", default=None, metavar="KEY[=NAME],...",
                   help="video features to take, renamed: top=head,wrist (default: all; one must be head)")
    p.add_argument("--codec", default="zstd", choices=["zstd", "gzip"])
    p.add_argument("--overwrite", action="store_true")
    p.set_defaults(func=cmd_data_import)

    p = sub.add_parser("policy-info", help="build a policy without data and print its parameter counts")
    p.add_argument("policy", help="foam, foam_no_fa, gimg_act, mt_act or baku")
    p.add_argument("--preset", default="paper", choices=PRESETS)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_policy_info)

    p = sub.add_parser("train", help="train a policy on recorded episodes")
    p.add_argument("--policy", required=True, help="foam, foam_no_fa, gimg_act, mt_act or baku")
    p.add_argument("--data", required=True, help="folder of .hdf5 episodes")
    p.add_argument("--out", required=True, help="run folder (checkpoints, logs)")
    p.add_argument("--preset", default="paper", choices=PRESETS)
    p.add_argument("--steps", type=int, default=10_000, help="total optimizer steps, counting before a resume")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--grad-accum", type=int, default=1, help="micro-batches per optimizer step")
    p.add_argument("--lr", type=float, default=None, help="override the preset's learning rate")
    p.add_argument("--backbone-lr", type=float, default=None, help="override the preset's image-backbone learning rate")
    p.add_argument("--schedule", default="constant", choices=["constant", "cosine"])
    p.add_argument("--warmup-steps", type=int, default=0, help="linear learning-rate warm-up")
    p.add_argument("--grad-clip-norm", type=float, default=None, help="clip the global gradient norm (default: off)")
    p.add_argument("--step-in-backward", action=argparse.BooleanOptionalAction, default=None,
                   help="update each parameter once its gradient is complete (less memory; default: "
                        "when gradients take >= 256 MiB and there is one process, no accumulation "
                        "and no clipping)")
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--save-every", type=int, default=1000)
    p.add_argument("--keep-last", type=int, default=None, metavar="N",
                   help="keep only the newest N step checkpoints (default: all); `last` is the newest")
    p.add_argument("--eval-every", type=int, default=500, help="steps between validation losses (0: last step only)")
    p.add_argument("--val-fraction", type=float, default=0.1, help="share of each task's episodes held out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split-seed", type=int, default=None,
                   help="seed of the train/val split alone (default: --seed), to vary the training "
                        "seed on the same episodes")
    p.add_argument("--num-workers", type=int, default=1, help="DataLoader worker processes")
    p.add_argument("--mixed-precision", default="no", choices=["no", "bf16"])
    p.add_argument("--resume", action="store_true", help="continue OUT from checkpoints/last, exactly")
    p.add_argument("--wandb", action="store_true", help="also log to Weights & Biases (needs wandb)")
    p.add_argument("--cpu", action="store_true", help="train on the CPU even where a GPU is visible")
    p.add_argument("--goal-source", default=None, metavar="generated:CKPT",
                   help="train on goals imagined by a `foam imagine` checkpoint (VLM-FoAM) instead of "
                        "the recorded last frames")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="change a PolicyConfig field of the preset (JSON value), repeatable: "
                        "--set image_shift=4 --set features.crop=[0.25,0.1,0.5,0.8]")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="closed-loop evaluation of a checkpoint")
    p.add_argument("checkpoint", help="a training folder (uses checkpoints/last) or a checkpoint folder")
    p.add_argument("--tasks", nargs="+", required=True, help="task, scenario or category names, or 'all'")
    p.add_argument("--trials", type=int, default=50, help="rollouts per task")
    p.add_argument("--out", required=True)
    p.add_argument("--goal", default="oracle", choices=["oracle", "none", "recorded", "generated"])
    p.add_argument("--goal-source", default=None,
                   help="episode file or folder for --goal recorded; imagination checkpoint for --goal generated")
    p.add_argument("--max-steps", type=int, default=450)
    p.add_argument("--render-size", type=parse_size, default=None, help="HxW the camera renders at (default: the size the training episodes were recorded at)")
    p.add_argument("--agg-range", type=int, default=100, help="temporal aggregation range r")
    p.add_argument("--agg-lambda", type=float, default=0.01, help="aggregation weight exp(-lambda*i)")
    p.add_argument("--query-every", type=int, default=None, help="query the policy every N steps (default: the checkpoint's query_every, 1 unless its preset says otherwise)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--videos", type=int, default=4, help="episodes to write as mp4")
    p.add_argument("--disturbance", default=None, choices=["distractor", "snatch"])
    p.add_argument("--bf16", action="store_true", help="bf16 autocast for the policy")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("deploy", help="run a policy on a robot (sim:TASK, ur:HOST, xarm:HOST) with safety "
                                      "limits; exit 1 on a safety stop, 130 on Ctrl-C")
    p.add_argument("checkpoint", help="a training folder (uses checkpoints/last) or a checkpoint folder")
    p.add_argument("--robot", required=True, help="sim:TASK, ur:HOST or xarm:HOST")
    p.add_argument("--instruction", required=True)
    goal = p.add_mutually_exclusive_group()
    goal.add_argument("--goal-image", default=None, help="PNG/JPEG of the scene done")
    goal.add_argument("--goal", default=None, help="generated:MODEL: imagine the goal from the first frame")
    p.add_argument("--hz", type=float, default=30.0, help="control rate (default 30)")
    p.add_argument("--max-steps", type=int, default=900, help="ticks of the episode (default 900)")
    p.add_argument("--record", default=None, metavar="DIR", help="write the episode file here")
    p.add_argument("--home", action="store_true", help="move the robot home (slowly, planned) before starting")
    p.add_argument("--camera", action="append", default=[], metavar="NAME=SOURCE",
                   help="a real arm's camera, repeatable: head=opencv:0, wrist=realsense:SERIAL")
    p.add_argument("--seed", type=int, default=0, help="sim: the reset seed (foam eval's trial i: 10000000+i)")
    p.add_argument("--max-joint-speed", type=float, default=1.0, help="rad/s cap of every joint (default 1.0)")
    p.add_argument("--workspace", type=parse_box, default=None, metavar="x0,y0,z0,x1,y1,z1",
                   help="box (m, robot base frame) the tool must stay in (default: off)")
    p.add_argument("--stale-after", type=float, default=0.25, help="stop on observations older than this (s)")
    p.add_argument("--max-overruns", type=int, default=5, help="stop after more overrunning ticks in a row")
    p.add_argument("--agg-range", type=int, default=100, help="temporal aggregation range r")
    p.add_argument("--agg-lambda", type=float, default=0.01, help="aggregation weight exp(-lambda*i)")
    p.add_argument("--query-every", type=int, default=None,
                   help="query the policy every N ticks (default: the checkpoint's)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_deploy)

    study = sub.add_parser("study", help="a whole experiment from one TOML file: record, train, evaluate, "
                                         "report; resumable").add_subparsers(dest="study_command", required=True)
    p = study.add_parser("run", help="run the study, or finish an interrupted one (finished stages are skipped)")
    p.add_argument("study", help="the study file, e.g. studies/cpu.toml")
    p.add_argument("--out", required=True, help="the study folder (data, runs, results, report)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--policies", nargs="+", default=None, metavar="NAME",
                       help="train and evaluate only these of the study's policies (default: all)")
    which.add_argument("--record-only", action="store_true",
                       help="record the episodes and stop (train and evaluate in a later run)")
    p.add_argument("--drop-cache", action="store_true",
                   help="once every policy is trained, delete training's frame cache (as large as the data)")
    p.set_defaults(func=cmd_study_run)
    p = study.add_parser("status", help="what is done, what runs, and an ETA; of a pooled or combined folder, "
                                        "whether its report is up to date with the folders it names")
    p.add_argument("dir", help="a study folder, or a `foam study pool` / `combine` folder")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_study_status)
    p = study.add_parser("report", help="rebuild report.md/json/png from the study folder alone, or a pooled or "
                                        "combined report from the study folders it names")
    p.add_argument("dir", help="a study folder (study.toml and results/<policy>/results.json), or the --out "
                               "of `foam study pool` or `foam study combine`")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_study_report)
    p = study.add_parser("pool", help="pool runs of one study that differ in [train] seed: medians over the "
                                      "runs and the claims tested over every run's pairs")
    p.add_argument("dirs", nargs="+", help="two or more study folders (study.toml and results/)")
    p.add_argument("--out", required=True, help="a new folder for the pooled report.md/json/png")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_study_pool)
    p = study.add_parser("combine", help="join studies that differ only in their tasks into one Table I "
                                         "(e.g. every scenario group at the CPU recipe)")
    p.add_argument("dirs", nargs="+", help="two or more study folders of disjoint tasks")
    p.add_argument("--out", required=True, help="a new folder for the combined report.md/json/png")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_study_combine)

    from foam.cli_imagine import add_imagine_parser

    add_imagine_parser(sub, parse_size)

    p = sub.add_parser("demo", help="the small end-to-end job that `make demo` runs")
    p.add_argument("--out", default="demo_out", help="folder for everything the demo writes")
    p.add_argument("--quick", action="store_true", help="an even smaller run (for tests)")
    p.set_defaults(func=cmd_demo)
    return parser


def _one_line(error: BaseException) -> str:
    # Some messages list several problems on their own lines; the contract is one line.
    text = ""
    for line in (line.strip() for line in str(error).splitlines()):
        if line:
            text += (" " if not text or text.endswith(":") else "; ") + line
    return text.strip()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    started = time.time()
    from foam.data.record import RecordError
    from foam.errors import InputFileError
    from foam.robot.base import RobotError

    try:
        status = args.func(args)
    # InputFileError (a damaged or wrong file: it names the file and the fix) is a ValueError;
    # OSError covers a full disk or a refused permission while writing.
    except (InputFileError, UsageError, ValueError, OSError, RecordError, ImportError, RobotError) as error:
        print(f"foam {args.command}: error: {_one_line(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"foam {args.command}: interrupted after {time.time() - started:.0f} s", file=sys.stderr)
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
