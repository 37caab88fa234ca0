"""Training-time image augmentation: random shifts (DrQ, Kostrikov et al. 2020).

With a dozen demonstrations per task a policy can memorise where things sit in the frame to
the pixel; shifting each sample by a few pixels makes it read what the frame shows instead.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def random_shift(
    images: torch.Tensor,
    goal_image: torch.Tensor | None,
    max_shift: int,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Shift each sample's frames (B, n_cam, 3, H, W) and goal (B, 3, H, W) by one random
    whole-pixel offset in [-max_shift, max_shift]^2, edges replicated.

    All images of a sample move together, so the goal stays aligned with the observation
    (the policy compares the two). Offsets come from ``generator`` (default: torch's global
    generator, which the trainer seeds and checkpoints, so a resumed run draws the same).
    """
    if max_shift <= 0:
        return images, goal_image
    batch, n_cameras, channels, height, width = images.shape
    frames = images if goal_image is None else torch.cat([images, goal_image[:, None]], dim=1)
    pad = (max_shift,) * 4
    padded = F.pad(frames.flatten(0, 1), pad, mode="replicate").unflatten(0, frames.shape[:2])
    offsets = torch.randint(0, 2 * max_shift + 1, (batch, 2), generator=generator)
    shifted = torch.stack([
        padded[b, :, :, dy:dy + height, dx:dx + width] for b, (dy, dx) in enumerate(offsets.tolist())
    ])
    if goal_image is None:
        return shifted, None
    return shifted[:, :n_cameras].contiguous(), shifted[:, n_cameras].contiguous()


def drop_instructions(
    embedding: torch.Tensor, probability: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Zero each sample's instruction embedding (B, D) with ``probability``.

    A sample without its instruction can only be solved from the goal image, so the policy
    must learn to read the goal; one with it keeps the language path. Draws come from
    ``generator`` (default: torch's global generator, seeded and checkpointed by the trainer).
    """
    if probability <= 0:
        return embedding
    keep = torch.rand(embedding.shape[0], 1, generator=generator, device=embedding.device) >= probability
    return embedding * keep.to(embedding.dtype)
