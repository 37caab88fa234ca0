"""Synthetic episodes that look like recordings, for tests and benchmarks without the simulator.

Frames resemble a head-camera render (a lit wall, a checker floor, a wooden table, four coloured
blocks, two arms sweeping smoothly), so compression ratios and decoding costs are close to those
of real episodes: a MuJoCo render of a similar scene compresses within ~20% of these frames.
Trajectories are smooth, the action leads the measured qpos, and grippers stay in [0, 1].
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from foam.data.episode import ARM_COLUMNS, GOAL_CAMERA, STATE_DIM, Episode

_BLOCK_COLOURS = ((0.8, 0.1, 0.1), (0.9, 0.8, 0.1), (0.1, 0.2, 0.8), (0.1, 0.7, 0.2))
_INITIAL_STATE_SIZE = 40


def synthetic_episode(
    rng: np.random.Generator,
    *,
    length: int = 30,
    image_size: tuple[int, int] = (48, 64),
    cameras: Sequence[str] = (GOAL_CAMERA,),
    task: str = "pick_left_red_block",
    instruction: str = "Pick the left red block",
    scenario: str = "pick_blocks",
    category: str = "block",
    seed: int = 0,
    fps: int = 50,
) -> Episode:
    """A valid :class:`Episode` whose arrays are drawn from ``rng``."""
    qpos, action = _trajectories(rng, length)
    qvel = np.gradient(qpos, axis=0) * fps if length > 1 else np.zeros_like(qpos)
    return Episode(
        task=task,
        instruction=instruction,
        scenario=scenario,
        category=category,
        seed=seed,
        fps=fps,
        qpos=qpos,
        qvel=qvel,
        action=action,
        initial_state=rng.normal(size=_INITIAL_STATE_SIZE),
        images={camera: synthetic_frames(rng, length, image_size) for camera in cameras},
    )


def synthetic_frames(rng: np.random.Generator, length: int, image_size: tuple[int, int]) -> np.ndarray:
    """``length`` frames (T, H, W, 3) uint8 of a sim-like scene with two moving arms."""
    height, width = image_size
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    v /= height
    u /= width
    light = (1.15 - 0.6 * np.hypot(u - 0.5, v - 0.3))[..., None]
    background = _static_scene(rng, u, v) * light
    frames = np.empty((length, height, width, 3), np.uint8)
    phases = rng.uniform(0.0, 2 * np.pi, size=4)
    for t in range(length):
        progress = t / max(length - 1, 1)
        frame = background.copy()
        for side, shoulder_u in enumerate((0.1, 0.9)):
            sign = 1.0 if side else -1.0
            hand = (
                0.5 + sign * 0.15 + 0.1 * np.sin(2 * np.pi * progress + phases[side]),
                0.6 + 0.1 * np.cos(2 * np.pi * progress + phases[side + 2]),
            )
            _draw_arm(frame, u, v, (shoulder_u, 1.0), hand)
        frames[t] = np.clip(frame * 255.0, 0, 255).astype(np.uint8)
    return frames


def _static_scene(rng: np.random.Generator, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    wall = np.stack([0.55 + 0.1 * v, 0.6 + 0.1 * v, 0.7 + 0.05 * v], axis=-1)
    tiles = ((np.floor(u * 12 / (0.5 + v)) + np.floor(v * 10 / (0.5 + v))) % 2)[..., None]
    floor = np.array([0.35, 0.33, 0.3], np.float32) + 0.08 * tiles
    scene = np.where((v < 0.35)[..., None], wall, floor).astype(np.float32)
    table = (v > 0.45) & (np.abs(u - 0.5) < 0.25 + 0.2 * (v - 0.45))
    grain = 0.04 * np.sin(u * 90 + 3 * np.sin(v * 7))
    scene[table] = np.array([0.55, 0.4, 0.25], np.float32) + grain[table, None]
    for colour in _BLOCK_COLOURS:
        centre_u, centre_v = rng.uniform(0.35, 0.65), rng.uniform(0.55, 0.85)
        block = (np.abs(u - centre_u) < 0.03) & (np.abs(v - centre_v) < 0.04)
        scene[block] = colour
    return scene


def _draw_arm(
    frame: np.ndarray, u: np.ndarray, v: np.ndarray, shoulder: tuple[float, float], hand: tuple[float, float]
) -> None:
    """A shaded capsule from shoulder to hand, drawn only inside its bounding box (it is cheap)."""
    radius = 0.03
    height, width = u.shape
    rows = slice(
        max(int((min(shoulder[1], hand[1]) - radius) * height), 0),
        min(int((max(shoulder[1], hand[1]) + radius) * height) + 1, height),
    )
    cols = slice(
        max(int((min(shoulder[0], hand[0]) - radius) * width), 0),
        min(int((max(shoulder[0], hand[0]) + radius) * width) + 1, width),
    )
    du, dv = hand[0] - shoulder[0], hand[1] - shoulder[1]
    pu, pv = u[rows, cols] - shoulder[0], v[rows, cols] - shoulder[1]
    along = np.clip((pu * du + pv * dv) / (du * du + dv * dv), 0.0, 1.0)
    distance = np.hypot(pu - along * du, pv - along * dv)
    inside = distance < radius
    shade = (0.75 - 6.0 * distance[inside])[:, None] * np.array([1.0, 1.0, 1.05], np.float32)
    frame[rows, cols][inside] = shade


def _trajectories(rng: np.random.Generator, length: int) -> tuple[np.ndarray, np.ndarray]:
    """(qpos, action), each (T, 14): smooth joint sweeps; grippers close halfway through."""
    time = np.linspace(0.0, 1.0, length)[:, None]
    frequency = rng.uniform(0.5, 1.5, size=STATE_DIM)
    phase = rng.uniform(0.0, 2 * np.pi, size=STATE_DIM)
    offset = rng.uniform(-1.0, 1.0, size=STATE_DIM)
    action = offset + 0.5 * np.sin(2 * np.pi * frequency * time + phase)
    gripper_columns = [arm * len(ARM_COLUMNS) + ARM_COLUMNS.index("gripper") for arm in range(2)]
    action[:, gripper_columns] = 1.0 / (1.0 + np.exp(-20.0 * (time - 0.5)))
    # The measured state trails the commanded target by one step, as a position servo does.
    qpos = np.concatenate([action[:1], action[:-1]], axis=0)
    return qpos, action
