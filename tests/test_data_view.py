"""Episode viewer: an mp4 with one frame per step and the joint plot."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import imageio.v3 as iio
import imageio_ffmpeg
import numpy as np

from foam.data.episode import write_episode
from foam.data.synthetic import synthetic_episode
from foam.data.view import view_episode


def test_view_writes_a_video_and_a_joint_plot(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    episode = synthetic_episode(rng, length=12, image_size=(48, 64), cameras=("wrist_left", "head"))
    path = write_episode(tmp_path / "episode_007.hdf5", episode)
    view = view_episode(path, tmp_path / "view")
    assert view.video == tmp_path / "view/episode_007.mp4"
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(view.video))
    assert frames == 12
    probe = subprocess.run(
        [imageio_ffmpeg.get_ffmpeg_exe(), "-i", str(view.video)], capture_output=True, text=True
    ).stderr
    width, height = map(int, re.search(r"(\d{2,})x(\d{2,})", probe).groups())
    # Both cameras side by side, then the goal panel as wide as both.
    assert width == 4 * 64 and height > 48
    plot = iio.imread(view.plot)
    assert plot.ndim == 3 and plot.shape[1] > plot.shape[0] > 100
    assert plot[..., :3].std() > 10  # something was drawn
