"""Placement samplers. Each takes the env's generator; none touches global random state."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Range = tuple[float, float]


def uniform(rng: np.random.Generator, bounds: Range) -> float:
    low, high = bounds
    return float(rng.uniform(low, high)) if high > low else float(low)


@dataclass(frozen=True)
class GridCluster:
    """A 2×2 cluster: slot centres at ``centre ± spacing`` in x and y, each jittered."""

    spacing: float = 0.05
    jitter: float = 0.006
    yaw: Range = (-0.3, 0.3)

    # Slot order: (+x,+y), (+x,-y), (-x,+y), (-x,-y): far-left, far-right, near-left, near-right.
    SLOTS = ((1, 1), (1, -1), (-1, 1), (-1, -1))

    def sample(self, rng: np.random.Generator, centre: np.ndarray) -> list[tuple[np.ndarray, float]]:
        out = []
        for sx, sy in self.SLOTS:
            offset = np.array([sx, sy]) * self.spacing + rng.uniform(-self.jitter, self.jitter, 2)
            out.append((centre + offset, uniform(rng, self.yaw)))
        return out


@dataclass(frozen=True)
class PoseRange:
    """A planar pose drawn uniformly from x, y and yaw ranges."""

    x: Range
    y: Range
    yaw: Range = (0.0, 0.0)

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        return np.array([uniform(rng, self.x), uniform(rng, self.y)]), uniform(rng, self.yaw)
