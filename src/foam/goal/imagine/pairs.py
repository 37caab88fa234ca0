"""Training triplets for goal imagination: (input image, edited image, instruction).

Two sources, freely mixed: a folder of our episodes (input = the first head frame, edited = the
episode's goal image, the last head frame; instruction = the episode's) and a JSONL file of
external triplets, one ``{"input": "a.png", "edited": "b.png", "instruction": "..."}`` per line,
image paths relative to the JSONL file's folder (how the paper added 16,000 RT-1 first/last
pairs). Every image is resized to the model's size with the same filter the policy uses.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from foam.errors import InputFileError, reading

GOAL_CAMERA = "head"
PAIRS_FIX = "give --data episode folders or JSONL files of {input, edited, instruction} lines"


@dataclass(frozen=True)
class PairSet:
    """``sources``/``targets`` (N, H, W, 3) uint8; per pair its instruction and, for episode
    pairs, its task, scenario and seed (None for external pairs)."""

    sources: np.ndarray
    targets: np.ndarray
    instructions: tuple[str, ...]
    names: tuple[str, ...]
    tasks: tuple[str | None, ...]
    scenarios: tuple[str | None, ...]
    seeds: tuple[int | None, ...]

    def __len__(self) -> int:
        return len(self.names)

    def subset(self, indices: Sequence[int]) -> PairSet:
        index = np.asarray(indices, dtype=np.int64)
        pick = lambda values: tuple(values[i] for i in index)  # noqa: E731
        return PairSet(self.sources[index], self.targets[index], pick(self.instructions),
                       pick(self.names), pick(self.tasks), pick(self.scenarios), pick(self.seeds))

    @staticmethod
    def concat(sets: Sequence[PairSet]) -> PairSet:
        return PairSet(np.concatenate([s.sources for s in sets]), np.concatenate([s.targets for s in sets]),
                       *(sum((getattr(s, name) for s in sets), ()) for name in
                         ("instructions", "names", "tasks", "scenarios", "seeds")))


def first_frame(path: str | Path) -> np.ndarray:
    """The first head frame of an episode, (H, W, 3) uint8."""
    from foam.data.episode import iter_frames

    return np.asarray(next(iter_frames(path, GOAL_CAMERA, batch_size=1))[0])


def episode_name(info) -> str:
    """An episode pair's name: its task and seed (the scene), not its file name, so that the
    same episode in another folder is recognised and another folder's ``ep00000`` is not."""
    return f"{info.task}@{info.seed}"


def episode_pairs(folder: str | Path, image_size: tuple[int, int]) -> PairSet:
    """One pair per episode file of ``folder``."""
    from foam.data.dataset import resize_frames
    from foam.data.episode import episode_files, read_episode, read_info

    files = episode_files(folder)
    if not files:
        raise InputFileError(folder, "holds no episode files", PAIRS_FIX)
    sources, targets, infos = [], [], []
    for path in files:
        info = read_info(path)
        if GOAL_CAMERA not in info.cameras:
            raise InputFileError(path, f"has no {GOAL_CAMERA} camera", "record with --cameras head")
        sources.append(first_frame(path))
        targets.append(read_episode(path, load_images=False).goal_image)
        infos.append(info)
    return PairSet(resize_frames(np.stack(sources), image_size), resize_frames(np.stack(targets), image_size),
                   tuple(i.instruction for i in infos), tuple(episode_name(i) for i in infos),
                   tuple(i.task for i in infos), tuple(i.scenario for i in infos), tuple(i.seed for i in infos))


def read_image(path: str | Path) -> np.ndarray:
    """An RGB image file as (H, W, 3) uint8 (alpha dropped, grey expanded); one-line error."""
    import imageio.v3 as iio

    with reading(path, "give an existing PNG or JPEG image"):
        image = np.asarray(iio.imread(path))
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] not in (3, 4) or image.dtype != np.uint8:
        raise InputFileError(path, f"is not an 8-bit RGB image (shape {image.shape}, {image.dtype})",
                             "give an 8-bit RGB PNG or JPEG")
    return image[..., :3]


def jsonl_pairs(path: str | Path, image_size: tuple[int, int]) -> PairSet:
    from foam.data.dataset import resize_frames

    path = Path(path)
    sources, targets, instructions, names = [], [], [], []
    with reading(path, PAIRS_FIX):
        lines = [line for line in path.read_text().splitlines() if line.strip()]
    for number, line in enumerate(lines, 1):
        try:
            entry = json.loads(line)
            source, target, instruction = entry["input"], entry["edited"], str(entry["instruction"])
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise InputFileError(path, f"line {number} is not an {{input, edited, instruction}} "
                                       f"object ({type(error).__name__})", PAIRS_FIX) from None
        sources.append(resize_frames(read_image(path.parent / source)[None], image_size)[0])
        targets.append(resize_frames(read_image(path.parent / target)[None], image_size)[0])
        instructions.append(instruction)
        names.append(f"{path.name}:{number}")
    if not names:
        raise InputFileError(path, "holds no triplets", PAIRS_FIX)
    none = (None,) * len(names)
    return PairSet(np.stack(sources), np.stack(targets), tuple(instructions), tuple(names), none, none, none)


def load_pairs(sources: Sequence[str | Path], image_size: tuple[int, int]) -> PairSet:
    """Episode folders and ``.jsonl`` files, in order."""
    sets = []
    for source in sources:
        source = Path(source)
        if source.is_dir():
            sets.append(episode_pairs(source, image_size))
        elif source.suffix == ".jsonl":
            sets.append(jsonl_pairs(source, image_size))
        else:
            raise InputFileError(source, "is neither an episode folder nor a .jsonl file", PAIRS_FIX)
    return PairSet.concat(sets)


def held_out_seeds(pairs: PairSet, fraction: float, seed: int) -> set[int]:
    """Seeds whose episodes are held out, for every task at once: sibling tasks recorded with
    one seed share the scene (the cabinet's placement), so a held-out scene is one no task
    trained on. ``round(fraction * seeds)`` of them (at least one when there are two), chosen
    by a seeded hash so the choice does not depend on file order."""
    seeds = sorted({s for s in pairs.seeds if s is not None})
    count = min(max(round(fraction * len(seeds)), 1), len(seeds) - 1) if len(seeds) >= 2 else 0
    ranked = sorted(seeds, key=lambda s: zlib.crc32(f"{seed}:{s}".encode()))
    return set(ranked[:count])


def split_pairs(pairs: PairSet, fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """(train, held-out) indices; external pairs always train."""
    held = held_out_seeds(pairs, fraction, seed)
    train = [i for i, s in enumerate(pairs.seeds) if s is None or s not in held]
    test = [i for i, s in enumerate(pairs.seeds) if s is not None and s in held]
    return train, test
