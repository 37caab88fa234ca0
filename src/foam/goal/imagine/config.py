"""The imagination model's configuration: one frozen dataclass, saved as config.json."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

KINDS = ("diffusion", "regression")
SPACES = ("latent", "pixel")
PREDICTIONS = ("epsilon", "v_prediction")
MIXED_PRECISIONS = ("no", "bf16")


@dataclass(frozen=True)
class ImagineConfig:
    """How the goal is imagined from (first frame, instruction).

    ``kind``: ``diffusion`` is InstructPix2Pix's recipe (a UNet denoises the goal conditioned on
    the first frame, concatenated as extra input channels, and on the instruction; sampled with
    image and text classifier-free guidance); ``regression`` is the deterministic baseline (the
    same UNet maps the first frame straight to the goal, L1 loss, one forward pass).

    ``space``: ``latent`` trains a small VAE here first (``vae_steps``) and runs the UNet on its
    4x smaller latents; ``pixel`` runs the UNet on the frames themselves. ``image_size`` is the
    whole head frame (the policy crops after, exactly as it crops recorded goals).

    ``mixed_precision``: ``bf16`` autocasts training's forward passes (2.1-2.3x faster on this
    CPU's AMX units for the VAE and the UNet); generation always runs in fp32.

    ``pretrained``: a full InstructPix2Pix checkpoint (``timbrooks/instruct-pix2pix`` layout, a
    Hub id or a folder): its UNet, VAE, CLIP text encoder and scheduler are fine-tuned instead,
    and the small-model fields (channels, VAE, MiniLM conditioning) are not used.
    """

    kind: str = "diffusion"
    space: str = "latent"
    image_size: tuple[int, int] = (96, 128)
    channels: tuple[int, ...] = (64, 128, 128)
    attention_levels: int = 1
    vae_channels: tuple[int, ...] = (16, 32, 64)
    latent_channels: int = 4
    vae_steps: int = 400
    vae_kl_weight: float = 1e-6
    vae_lr: float = 1e-3
    train_timesteps: int = 1000
    prediction: str = "epsilon"
    sample_steps: int = 20
    image_guidance: float = 1.5
    text_guidance: float = 3.0
    conditioning_dropout: float = 0.05
    lr: float = 3e-4
    batch_size: int = 16
    mixed_precision: str = "no"
    holdout_fraction: float = 0.125
    seed: int = 0
    pretrained: str | None = None

    def __post_init__(self) -> None:
        for name, value, allowed in (("kind", self.kind, KINDS), ("space", self.space, SPACES),
                                     ("prediction", self.prediction, PREDICTIONS),
                                     ("mixed_precision", self.mixed_precision, MIXED_PRECISIONS)):
            if value not in allowed:
                raise ValueError(f"imagine config: {name}={value!r}; choose one of {', '.join(allowed)}")
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "channels", tuple(int(v) for v in self.channels))
        object.__setattr__(self, "vae_channels", tuple(int(v) for v in self.vae_channels))
        height, width = self.image_size
        factor = self.downsample * 2 ** (len(self.channels) - 1)
        if self.pretrained is None and (height % factor or width % factor):
            raise ValueError(f"imagine config: image_size {height}x{width} must be a multiple of "
                             f"{factor} (the VAE's and the UNet's downsampling); pick e.g. 96x128")
        if not 0 <= self.attention_levels <= len(self.channels):
            raise ValueError(f"imagine config: attention_levels={self.attention_levels}, expected "
                             f"0..{len(self.channels)}")
        if not 0 <= self.conditioning_dropout <= 1 / 3:
            raise ValueError(f"imagine config: conditioning_dropout={self.conditioning_dropout}, "
                             "expected 0..1/3 (each of text, image, both is dropped this often)")
        if not 0 < self.holdout_fraction < 1:
            raise ValueError(f"imagine config: holdout_fraction={self.holdout_fraction}, expected (0, 1)")

    @property
    def latent(self) -> bool:
        return self.pretrained is not None or self.space == "latent"

    @property
    def downsample(self) -> int:
        """How much smaller the UNet's input is than the frame (the VAE's factor)."""
        if self.pretrained is not None:
            return 8
        return 2 ** (len(self.vae_channels) - 1) if self.space == "latent" else 1

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ImagineConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"imagine config: unknown fields {unknown}")
        return cls(**values)

    def save(self, path: Path) -> None:
        temp = path.with_name(f".{path.name}.tmp")
        temp.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        temp.replace(path)
