"""`make demo`: the small end-to-end job on an embedded default.

Today it shows the benchmark side of the pipeline: the scripted experts' success table over
the implemented tasks and a video of one expert episode with its instruction and goal image.
"""

from __future__ import annotations

import time
from pathlib import Path

from foam.sim.rollout import expert_report

VIDEO_TASK = "open_middle_drawer"


def record_expert_video(task: str, path: Path, seed: int = 0, size: tuple[int, int] = (240, 320)) -> Path:
    """An mp4 of one expert episode: head camera beside the final (goal) frame, instruction below."""
    import foam
    from foam.sim.rollout import run_expert_episode
    from foam.video import VideoWriter, compose_rollout_frame

    env = foam.make(task, image_size=size)
    frames, flags = [], []
    run_expert_episode(env, seed, on_step=lambda obs, action, next_obs, info: (
        frames.append(next_obs["images"]["head"]), flags.append(info["success"])))
    goal = frames[-1]
    with VideoWriter(path, fps=50) as video:
        for step, (frame, success) in enumerate(zip(frames, flags)):
            video.write(compose_rollout_frame(frame, goal, env.unwrapped.task.instruction, step, success))
    env.close()
    return path


def run_demo(out: Path, quick: bool = False) -> None:
    import foam

    started = time.time()
    out.mkdir(parents=True, exist_ok=True)
    episodes = 1 if quick else 3
    tasks = [t.name for t in foam.tasks()]
    print(f"FoAM demo: scripted experts on {len(tasks)} tasks, {episodes} episodes each (seeds 0..{episodes - 1})")
    width = max(map(len, tasks))
    print(f"{'task':<{width}}  category  success")
    for task in tasks:
        report = expert_report(task, episodes, seed=0)
        print(f"{task:<{width}}  {foam.get_task(task).category:<8}  {report.successes}/{report.episodes}")
    video = record_expert_video(VIDEO_TASK, out / f"expert_{VIDEO_TASK}.mp4", size=(120, 160) if quick else (240, 320))
    print(f"wrote {video}")
    print(f"demo finished in {time.time() - started:.0f} s")
