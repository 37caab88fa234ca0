import contextlib
import gc
import warnings

import imageio.v2 as imageio
import numpy as np
import pytest

from foam.video import VideoWriter, compose_rollout_frame

INSTRUCTION = "Pick the right red block"


def image(height: int, width: int, colour: tuple[int, int, int]) -> np.ndarray:
    return np.full((height, width, 3), colour, dtype=np.uint8)


def read_video(path) -> list[np.ndarray]:
    # imageio's ffmpeg reader leaves its pipes to the garbage collector (the writer under test
    # closes its own). Collect them here with their ResourceWarning silenced, so that under
    # -W error they are not reported against whichever test happens to run the collector.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResourceWarning)
        with imageio.get_reader(path, format="FFMPEG") as reader:
            frames = [np.asarray(frame) for frame in reader]
        del reader
        gc.collect()
    return frames


def test_frame_layout():
    camera, goal = image(120, 160, (200, 0, 0)), image(120, 160, (0, 0, 200))
    frame = compose_rollout_frame(camera, goal, INSTRUCTION, 3, False)
    assert frame.dtype == np.uint8 and frame.shape[1] == 320 and frame.shape[0] > 120
    # Camera on the left, goal on the right (sampled away from the panel labels).
    assert tuple(frame[100, 80]) == (200, 0, 0)
    assert tuple(frame[100, 240]) == (0, 0, 200)
    # Some text was drawn in the strip below the panels.
    assert len(np.unique(frame[120:].reshape(-1, 3), axis=0)) > 1


def test_frame_size_is_constant_over_a_rollout_and_text_matters():
    camera = image(120, 160, (10, 120, 10))
    frames = [compose_rollout_frame(camera, camera, INSTRUCTION, step, success)
              for step, success in [(0, False), (449, True), (7, None)]]
    assert len({frame.shape for frame in frames}) == 1
    assert not np.array_equal(frames[0], frames[1])  # step and success flag are shown
    other = compose_rollout_frame(camera, camera, "Open the cabinet top drawer", 0, False)
    assert not np.array_equal(frames[0][120:], other[120:])


def test_missing_goal_and_goal_of_other_size():
    camera = image(96, 128, (0, 0, 0))
    without = compose_rollout_frame(camera, None, INSTRUCTION, 0, None)
    resized = compose_rollout_frame(camera, image(480, 640, (0, 200, 0)), INSTRUCTION, 0, None)
    assert without.shape == resized.shape
    assert tuple(resized[80, 200]) == (0, 200, 0)
    assert tuple(without[90, 250]) == (96, 96, 96)  # the grey placeholder panel


def test_long_instruction_wraps_and_text_scales_with_size():
    long = " ".join(["Use the left arm to cover the upper left marker with the red block"] * 3)
    small = compose_rollout_frame(image(120, 160, (0, 0, 0)), None, long, 0, True)
    short = compose_rollout_frame(image(120, 160, (0, 0, 0)), None, INSTRUCTION, 0, True)
    assert small.shape[0] > short.shape[0]
    big = compose_rollout_frame(image(480, 640, (0, 0, 0)), None, INSTRUCTION, 0, True)
    assert big.shape[0] - 480 == 2 * (short.shape[0] - 120)  # 1280 px wide: text at 2x


def test_rejects_non_uint8_images():
    with pytest.raises(ValueError, match="uint8"):
        compose_rollout_frame(np.zeros((8, 8, 3)), None, INSTRUCTION, 0, None)
    with pytest.raises(ValueError, match="goal_rgb"):
        compose_rollout_frame(image(8, 8, (0, 0, 0)), np.zeros((8, 8)), INSTRUCTION, 0, None)


def test_writes_mp4_padded_to_even_size(tmp_path):
    path = tmp_path / "videos" / "rollout.mp4"
    colours = [(230, 30, 30), (30, 230, 30), (30, 30, 230)] * 3
    with VideoWriter(path, fps=10) as writer:
        for colour in colours:
            writer.write(image(45, 61, colour))
    assert writer.frames_written == len(colours)
    frames = read_video(path)
    assert len(frames) == len(colours)
    assert all(frame.shape == (46, 62, 3) for frame in frames)
    for frame, colour in zip(frames, colours):
        # Lossy, chroma-subsampled: compare the inside of the frame, loosely.
        assert np.abs(frame[8:-8, 8:-8].astype(int) - colour).mean() < 12
    assert sorted(p.name for p in path.parent.iterdir()) == ["rollout.mp4"]
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert path.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777  # not the temp file's 0600


def test_writes_composed_rollout_frames(tmp_path):
    camera = image(120, 160, (90, 90, 90))
    frames = [compose_rollout_frame(camera, None, INSTRUCTION, t, t > 3) for t in range(6)]
    with VideoWriter(tmp_path / "r.mp4", fps=50) as writer:
        for frame in frames:
            writer.write(frame)
    decoded = read_video(writer.close())  # close again is a no-op returning the path
    assert len(decoded) == 6
    height, width = frames[0].shape[:2]
    assert decoded[0].shape == (height + height % 2, width + width % 2, 3)


def test_exception_leaves_no_file(tmp_path):
    path = tmp_path / "crashed.mp4"
    with pytest.raises(KeyboardInterrupt):
        with VideoWriter(path) as writer:
            writer.write(image(16, 16, (0, 0, 0)))
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_frame_size_must_not_change(tmp_path):
    with pytest.raises(ValueError, match="differs from the first frame"):
        with VideoWriter(tmp_path / "v.mp4") as writer:
            writer.write(image(16, 16, (0, 0, 0)))
            writer.write(image(16, 18, (0, 0, 0)))
    assert list(tmp_path.iterdir()) == []


def test_closing_without_frames_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        VideoWriter(tmp_path / "empty.mp4").close()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("crash", [False, True])
def test_writer_closes_its_ffmpeg_pipes(tmp_path, crash):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        with pytest.raises(RuntimeError) if crash else contextlib.nullcontext():
            with VideoWriter(tmp_path / "v.mp4") as writer:
                writer.write(image(16, 16, (0, 0, 0)))
                if crash:
                    raise RuntimeError("rollout crashed")
        del writer
        gc.collect()
    assert [str(w.message) for w in caught if issubclass(w.category, ResourceWarning)] == []
