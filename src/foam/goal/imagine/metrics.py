"""``foam imagine eval``: how good are imagined goals on held-out episodes.

- PSNR and SSIM (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, per channel, averaged)
  of the imagined goal against the episode's true goal image, both at the model's size.
- Sibling accuracy: the imagined goal is nearer to its own task's true goal than to the true
  goal of every sibling task recorded with the same seed (the same scene: top vs middle vs
  bottom drawer; left vs right block). Feature space: RGB pixels area-averaged to 24x32, L2 —
  coarse on purpose, so it compares where things are (which drawer is out) rather than noise.
  The paper's failure mode (goals that show the wrong drawer) is what this number catches.

Two baselines are scored the same way: ``first_frame`` (the initial observation as the goal)
and ``task_mean`` (the mean training goal of the episode's task).
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

FEATURE_SIZE = (24, 32)


def generation_seed(instruction: str, seed: int) -> int:
    """The noise seed for imagining the goal of ``(instruction, episode seed)``: evaluation and
    the training-goal cache use it, so reruns give the same goals."""
    return zlib.crc32(f"{instruction}\0{int(seed)}".encode())


def psnr(images: np.ndarray, references: np.ndarray) -> np.ndarray:
    """Per image, in dB (uint8 range); identical images give inf."""
    error = ((images.astype(np.float64) - references.astype(np.float64)) ** 2).mean(axis=(1, 2, 3))
    with np.errstate(divide="ignore"):
        return 10 * np.log10(255.0**2 / error)


def ssim(images: np.ndarray, references: np.ndarray) -> np.ndarray:
    """Per image mean SSIM over channels and valid window positions."""
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).double()
    y = torch.from_numpy(np.ascontiguousarray(references)).permute(0, 3, 1, 2).double()
    coords = torch.arange(11, dtype=torch.float64) - 5
    gauss = torch.exp(-coords**2 / (2 * 1.5**2))
    gauss = gauss / gauss.sum()
    window = (gauss[:, None] * gauss[None, :]).expand(3, 1, 11, 11)
    blur = lambda t: F.conv2d(t, window, groups=3)  # noqa: E731
    mu_x, mu_y = blur(x), blur(y)
    var_x = blur(x * x) - mu_x**2
    var_y = blur(y * y) - mu_y**2
    cov = blur(x * y) - mu_x * mu_y
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    value = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return value.mean(dim=(1, 2, 3)).numpy()


def features(images: np.ndarray) -> np.ndarray:
    from foam.data.dataset import resize_frames

    return resize_frames(np.asarray(images), FEATURE_SIZE).reshape(len(images), -1).astype(np.float64)


def sibling_correct(guesses: np.ndarray, own: np.ndarray, siblings: Sequence[np.ndarray]) -> list[bool | None]:
    """Per guess: nearer (feature L2) its own true goal than every sibling's; None without siblings."""
    guess_f, own_f = features(guesses), features(own)
    result: list[bool | None] = []
    for i, rivals in enumerate(siblings):
        if len(rivals) == 0:
            result.append(None)
            continue
        own_distance = np.linalg.norm(guess_f[i] - own_f[i])
        rival_distance = np.linalg.norm(features(rivals) - guess_f[i], axis=1).min()
        result.append(bool(own_distance < rival_distance))
    return result


def _score(guesses: np.ndarray, truth: np.ndarray, siblings: Sequence[np.ndarray]) -> dict[str, Any]:
    correct = [c for c in sibling_correct(guesses, truth, siblings) if c is not None]
    return {"psnr": float(np.mean(np.minimum(psnr(guesses, truth), 100.0))),
            "ssim": float(np.mean(ssim(guesses, truth))),
            "sibling_accuracy": float(np.mean(correct)) if correct else None,
            "sibling_trials": len(correct)}


def evaluate_imagination(checkpoint: str | Path, data: Sequence[str | Path], *, steps: int | None = None,
                         image_guidance: float | None = None, text_guidance: float | None = None,
                         grid: str | Path | None = None, grid_rows: int = 6) -> dict[str, Any]:
    """Scores of the model and the two baselines on the episodes of ``data`` the checkpoint did
    not train on (its ``split.json``); ``grid`` also writes a (first, imagined, true) PNG."""
    from foam.goal.imagine.model import load_imaginer, resolve_checkpoint
    from foam.goal.imagine.pairs import load_pairs
    from foam.goal.imagine.training import SPLIT_FILE

    checkpoint = resolve_checkpoint(checkpoint)
    model = load_imaginer(checkpoint)
    trained = set(json.loads((checkpoint / SPLIT_FILE).read_text())["train"])
    pairs = load_pairs(data, model.config.image_size)
    held = [i for i, name in enumerate(pairs.names) if name not in trained and pairs.tasks[i] is not None]
    if not held:
        raise ValueError(f"{', '.join(map(str, data))} holds no episode the checkpoint did not train "
                         "on; give the run's --data (its held-out seeds) or new episodes")
    by_scene: dict[tuple, list[int]] = {}
    for i in range(len(pairs)):
        by_scene.setdefault((pairs.scenarios[i], pairs.seeds[i]), []).append(i)
    siblings = [pairs.targets[[j for j in by_scene[(pairs.scenarios[i], pairs.seeds[i])]
                               if pairs.tasks[j] != pairs.tasks[i]]] for i in held]
    truth = pairs.targets[held]
    imagined = model.generate(pairs.sources[held], [pairs.instructions[i] for i in held],
                              [generation_seed(pairs.instructions[i], pairs.seeds[i]) for i in held], steps,
                              image_guidance, text_guidance)
    task_means = {}
    for task in {pairs.tasks[i] for i in held}:
        members = [i for i, name in enumerate(pairs.names) if name in trained and pairs.tasks[i] == task]
        if members:
            task_means[task] = pairs.targets[members].astype(np.float64).mean(0).round().astype(np.uint8)
    methods = {"model": imagined, "first_frame": pairs.sources[held]}
    if all(pairs.tasks[i] in task_means for i in held):
        methods["task_mean"] = np.stack([task_means[pairs.tasks[i]] for i in held])
    report: dict[str, Any] = {"checkpoint": str(checkpoint), "held_out": len(held),
                              "image_size": list(model.config.image_size),
                              "sample_steps": steps or model.config.sample_steps,
                              "image_guidance": image_guidance or model.config.image_guidance,
                              "text_guidance": text_guidance or model.config.text_guidance,
                              "feature_space": f"RGB area-averaged to {FEATURE_SIZE[0]}x{FEATURE_SIZE[1]}, L2",
                              "methods": {}, "per_scenario": {}}
    for name, guesses in methods.items():
        report["methods"][name] = _score(guesses, truth, siblings)
    for scenario in sorted({pairs.scenarios[i] for i in held}):
        rows = [k for k, i in enumerate(held) if pairs.scenarios[i] == scenario]
        report["per_scenario"][scenario] = {
            name: _score(guesses[rows], truth[rows], [siblings[k] for k in rows])
            for name, guesses in methods.items()}
        # How far apart the siblings' true goals are (near 0: the tasks end alike, so sibling
        # accuracy there is a coin toss by design).
        gaps = [np.linalg.norm(features(siblings[k]) - features(truth[k:k + 1]), axis=1).min()
                for k in rows if len(siblings[k])]
        report["per_scenario"][scenario]["sibling_goal_distance"] = float(np.mean(gaps)) if gaps else None
    if grid is not None:
        # One row per task in turn, so every task of the data shows.
        by_task: dict[str, list[int]] = {}
        for k, i in enumerate(held):
            by_task.setdefault(pairs.tasks[i], []).append(k)
        rows = [k for group in zip(*by_task.values()) for k in group] if by_task else []
        rows = (rows + [k for k in range(len(held)) if k not in rows])[:grid_rows]
        write_grid(grid, pairs.sources[held][rows], imagined[rows], truth[rows],
                   [pairs.instructions[held[k]] for k in rows])
        report["grid"] = str(grid)
    return report


def write_grid(path: str | Path, firsts: np.ndarray, imagined: np.ndarray, truth: np.ndarray,
               captions: Sequence[str]) -> Path:
    """A PNG: one row per episode, columns first frame | imagined goal | true goal."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path = Path(path)
    rows = len(firsts)
    figure = Figure(figsize=(7.5, 2.1 * rows), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, 3, squeeze=False)
    for row in range(rows):
        for column, (image, title) in enumerate(zip((firsts[row], imagined[row], truth[row]),
                                                    ("first frame", "imagined goal", "true goal"), strict=True)):
            axes[row, column].imshow(image)
            axes[row, column].set_xticks([])
            axes[row, column].set_yticks([])
            if row == 0:
                axes[row, column].set_title(title, fontsize=9)
        axes[row, 0].set_ylabel(captions[row].replace("Open the cabinet ", "open ").replace(
            "Close the cabinet ", "close "), fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    temp = path.with_name(f".{path.stem}.tmp.png")
    figure.savefig(temp, dpi=110)
    temp.replace(path)
    return path
