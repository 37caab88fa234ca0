"""Rollout and episode videos: annotated frames and an atomic mp4 writer.

``compose_rollout_frame`` puts the camera view beside the goal image with the instruction and
the step's status written below them; ``VideoWriter`` encodes such frames to H.264 mp4.
Both serve the evaluator's rollout videos and the data viewer.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import TracebackType
from typing import Any

import imageio_ffmpeg
import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw, ImageFont

from foam.files import temp_path_beside

__all__ = ["VideoWriter", "compose_rollout_frame"]

# PIL's built-in bitmap font needs no font file, so frames look the same on every machine.
_FONT = ImageFont.load_default_imagefont()
_LINE_HEIGHT = 12  # the bitmap font's glyphs are 11 px tall, plus 1 px leading
_MARGIN = 4
_BACKGROUND = (24, 24, 24)
_TEXT = (235, 235, 235)
_MUTED = (150, 150, 150)
_SUCCESS = (80, 220, 100)
_PLACEHOLDER = (96, 96, 96)
# Text is drawn at 1 px per font pixel, then enlarged by an integer factor so that it keeps
# about the same share of the frame at 120x160 and at 480x640.
_TEXT_BASE_WIDTH = 640


def _check_rgb(name: str, image: Any) -> NDArray[np.uint8]:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"{name} must be an (H, W, 3) uint8 array, got {image.dtype} "
                         f"{image.shape}")
    return image


def _wrap(text: str, width: int) -> list[str]:
    """Greedy word wrap to ``width`` pixels of the bitmap font (a lone long word overflows)."""
    lines: list[str] = []
    for word in text.split():
        if lines and _FONT.getlength(f"{lines[-1]} {word}") <= width:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return lines or [""]


def _text_box(text: str, background: tuple[int, int, int], scale: int) -> Image.Image:
    """One line of text on its own background, enlarged ``scale`` times."""
    width = round(_FONT.getlength(text)) + 2 * _MARGIN
    box = Image.new("RGB", (width, _LINE_HEIGHT + _MARGIN), background)
    ImageDraw.Draw(box).text((_MARGIN, _MARGIN // 2), text, font=_FONT, fill=_TEXT)
    return _enlarge(box, scale)


def _enlarge(image: Image.Image, scale: int) -> Image.Image:
    # Nearest-neighbour keeps the enlarged bitmap glyphs sharp.
    return image.resize((image.width * scale, image.height * scale), Image.Resampling.NEAREST)


def compose_rollout_frame(
    camera_rgb: NDArray[np.uint8],
    goal_rgb: NDArray[np.uint8] | None,
    instruction: str,
    step: int,
    success: bool | None,
) -> NDArray[np.uint8]:
    """One video frame: ``[camera | goal]`` above the instruction and a status line.

    The goal image is resized to the camera's size; ``None`` (a policy without a goal image)
    gives a grey panel, so every frame of a video has the same layout. ``success`` is the
    step's success flag; ``None`` (e.g. a recorded episode in the data viewer) omits it.
    The frame's size depends only on the camera size and the instruction, so all frames of
    one rollout can go into one video.
    """
    camera = _check_rgb("camera_rgb", camera_rgb)
    height, width = camera.shape[:2]
    scale = max(1, (2 * width) // _TEXT_BASE_WIDTH)
    if goal_rgb is None:
        goal = Image.new("RGB", (width, height), _PLACEHOLDER)
        note = _text_box("no goal image", _PLACEHOLDER, scale)
        goal.paste(note, ((width - note.width) // 2, (height - note.height) // 2))
    else:
        goal = Image.fromarray(_check_rgb("goal_rgb", goal_rgb))
        if goal.size != (width, height):
            goal = goal.resize((width, height), Image.Resampling.BILINEAR)

    panels = Image.new("RGB", (2 * width, height))
    for offset, (panel, name) in enumerate([(Image.fromarray(camera), "camera"), (goal, "goal")]):
        panels.paste(panel, (offset * width, 0))
        # The panel's name in its top-left corner, on a dark box so it reads on any scene.
        panels.paste(_text_box(name, _BACKGROUND, scale), (offset * width, 0))

    text_width = (2 * width) // scale
    lines = _wrap(instruction, text_width - 2 * _MARGIN)
    strip = Image.new("RGB", (text_width, (len(lines) + 1) * _LINE_HEIGHT + 2 * _MARGIN),
                      _BACKGROUND)
    draw = ImageDraw.Draw(strip)
    for row, line in enumerate(lines):
        draw.text((_MARGIN, _MARGIN + row * _LINE_HEIGHT), line, font=_FONT, fill=_TEXT)
    status_y = _MARGIN + len(lines) * _LINE_HEIGHT
    draw.text((_MARGIN, status_y), f"step {step}", font=_FONT, fill=_MUTED)
    if success is not None:
        status, colour = ("success", _SUCCESS) if success else ("no success yet", _MUTED)
        # Right-aligned by hand: the bitmap font ignores text anchors.
        status_x = text_width - _MARGIN - round(_FONT.getlength(status))
        draw.text((status_x, status_y), status, font=_FONT, fill=colour)
    # When the panels' width is not a multiple of the scale, the frame's background fills
    # the last few columns.
    strip = _enlarge(strip, scale)

    frame = Image.new("RGB", (2 * width, height + strip.height), _BACKGROUND)
    frame.paste(panels, (0, 0))
    frame.paste(strip, (0, height))
    return np.array(frame)  # a writable copy, not a view of PIL's buffer


class VideoWriter:
    """H.264 mp4 writer for RGB frames; the file appears under ``path`` only when complete.

    Frames go to a temporary file beside ``path`` that ``close`` renames into place; leaving
    the ``with`` block by an exception deletes it instead, so a crashed rollout never leaves
    a truncated video. All frames must have the first frame's size. Odd sizes are padded
    with black by one row or column, since yuv420p needs even dimensions (imageio's default
    would instead rescale to a multiple of 16).

    Args:
        path: the .mp4 to write.
        fps: frames per second; 50 is the control rate, so one frame per step is real time.
        crf: x264 constant rate factor (0 lossless, 23 x264's default, 51 worst).
    """

    def __init__(self, path: str | os.PathLike[str], fps: float = 50.0, crf: int = 23) -> None:
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        if not 0 <= crf <= 51:
            raise ValueError(f"crf must be in [0, 51], got {crf}")
        self.path = Path(path)
        self.fps = fps
        self.crf = crf
        self.frames_written = 0
        self._frame_shape: tuple[int, ...] | None = None
        self._encoder: Any = None  # imageio-ffmpeg's write_frames generator, from 1st frame
        self._tmp: Path | None = None
        self._closed = False

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()

    def write(self, frame: NDArray[np.uint8]) -> None:
        """Append one (H, W, 3) uint8 frame."""
        if self._closed:
            raise RuntimeError(f"{self.path} is already closed")
        frame = _check_rgb("frame", frame)
        if self._frame_shape is None:
            self._start(frame.shape)
        elif frame.shape != self._frame_shape:
            raise ValueError(f"frame shape {frame.shape} differs from the first frame's "
                             f"{self._frame_shape}")
        height, width = frame.shape[:2]
        frame = np.pad(frame, ((0, height % 2), (0, width % 2), (0, 0)))
        self._encoder.send(np.ascontiguousarray(frame))
        self.frames_written += 1

    def close(self) -> Path:
        """Finish encoding and move the video into place; returns its path."""
        if self._closed:
            return self.path
        if self._encoder is None:
            self._closed = True
            raise ValueError(f"no frames were written to {self.path}")
        try:
            self._encoder.close()  # ffmpeg flushes and exits
            # imageio-ffmpeg does not check ffmpeg's exit status; an empty file betrays it.
            if self._tmp.stat().st_size == 0:
                raise RuntimeError(f"ffmpeg wrote nothing for {self.path}")
            os.replace(self._tmp, self.path)
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise
        finally:
            self._closed = True
        return self.path

    def discard(self) -> None:
        """Stop encoding and delete the partial video; ``path`` is left untouched."""
        if self._closed:
            return
        if self._encoder is not None:
            try:
                self._encoder.close()
            finally:
                self._tmp.unlink(missing_ok=True)
        self._closed = True

    def _start(self, shape: tuple[int, ...]) -> None:
        height, width = shape[:2]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = temp_path_beside(self.path, suffix=".tmp.mp4")
        self._frame_shape = shape
        self._encoder = imageio_ffmpeg.write_frames(
            str(self._tmp),
            size=(width + width % 2, height + height % 2),
            fps=self.fps,
            codec="libx264",
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            quality=None,  # rate control via crf below instead of imageio's 0-10 scale
            macro_block_size=1,  # padding to even is done here; never rescale
            ffmpeg_log_level="error",
            output_params=["-crf", str(self.crf), "-movflags", "+faststart"],
        )
        self._encoder.send(None)  # run the generator up to its first yield (starts ffmpeg)
