"""Look at one episode: an mp4 of its cameras beside the goal image, and a plot of its joints.

The plot draws, per column of [left j1..j6, left gripper, right j1..j6, right gripper] (one row
per arm; other robots' episodes, e.g. a 7-joint arm and a gripper, get one row of their columns),
the commanded action against the measured qpos, so tracking lag, saturated grippers or a stalled
arm show at a glance. It renders through matplotlib's Agg canvas directly, never pyplot, so no
GUI backend is chosen or needed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from foam.data.episode import (
    ARM_COLUMNS,
    ARMS,
    GOAL_CAMERA,
    STATE_DIM,
    Episode,
    column_names,
    iter_frames,
    read_episode,
    read_info,
)
from foam.video import VideoWriter, compose_rollout_frame


@dataclass(frozen=True)
class EpisodeView:
    """The files :func:`view_episode` wrote."""

    video: Path
    plot: Path


def view_episode(path: str | Path, out_dir: str | Path) -> EpisodeView:
    """Write ``<stem>.mp4`` (cameras | goal image, instruction, step) and ``<stem>_joints.png``."""
    path = Path(path)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    episode = read_episode(path, load_images=False)
    video = _write_video(path, episode, out_dir / f"{path.stem}.mp4")
    plot = plot_joints(episode, out_dir / f"{path.stem}_joints.png", title=path.name)
    return EpisodeView(video=video, plot=plot)


def _write_video(path: Path, episode: Episode, out: Path) -> Path:
    # The head camera first (it is the goal's view), the others to its right.
    cameras = sorted(read_info(path).cameras, key=lambda camera: (camera != GOAL_CAMERA, camera))
    streams = [iter_frames(path, camera) for camera in cameras]
    goal = episode.goal_image
    step = 0
    with VideoWriter(out, fps=episode.fps) as writer:
        for batches in zip(*streams, strict=True):
            for frames in zip(*batches, strict=True):
                panel = np.concatenate(frames, axis=1)
                goal_panel = _letterbox(goal, panel.shape)
                writer.write(compose_rollout_frame(panel, goal_panel, episode.instruction, step, success=None))
                step += 1
    return out


def _letterbox(image: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``image`` centred on black at ``shape`` (the cameras side by side), so it keeps its aspect."""
    height, width = image.shape[:2]
    if (height, width) == tuple(shape[:2]):
        return image
    canvas = np.zeros((shape[0], shape[1], 3), np.uint8)
    top, left = (shape[0] - height) // 2, (shape[1] - width) // 2
    canvas[top : top + height, left : left + width] = image
    return canvas


def plot_joints(episode: Episode, out: str | Path, title: str = "") -> Path:
    """Action vs measured qpos over time, a 2 x 7 grid (one row per arm) for the simulator's
    14 columns, one row of columns otherwise; returns ``out``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(out)
    seconds = np.arange(episode.length) / episode.fps
    width = max(episode.qpos.shape[1], episode.action.shape[1])
    if episode.qpos.shape[1] == episode.action.shape[1] == STATE_DIM:
        rows = [[f"{arm} {name}" for name in ARM_COLUMNS] for arm in ARMS]
    else:
        rows = [list(column_names(width))]
    figure = Figure(figsize=(3.0 * len(rows[0]), 2.6 * len(rows)), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(len(rows), len(rows[0]), sharex=True, squeeze=False)
    for row, names in enumerate(rows):
        for column, name in enumerate(names):
            index = row * len(names) + column
            axis = axes[row][column]
            for values, label, style in ((episode.qpos, "qpos (measured)", "-"),
                                         (episode.action, "action (target)", "--")):
                if index < values.shape[1]:
                    axis.plot(seconds, values[:, index], label=label, linewidth=1.2, linestyle=style)
            if len(rows) == len(ARMS):  # the simulator's layout, whose units are known
                name += " [0 open, 1 closed]" if name.endswith("gripper") else " [rad]"
            axis.set_title(name, fontsize=9)
            if row == len(rows) - 1:
                axis.set_xlabel("time [s]")
    axes[0][0].legend(fontsize=7, loc="best")
    figure.suptitle(f"{title}  {episode.task}: {episode.instruction}  (seed {episode.seed})".strip(), fontsize=10)
    figure.savefig(out, dpi=80)
    return out
