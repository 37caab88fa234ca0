"""ResNet-18 image encoders with optional FiLM conditioning and a configurable width.

One implementation serves every policy: FoAM's FiLM-ResNet18 observation encoder (FiLM in
stages 2-4 after the second batch norm of each block), the plain goal encoder, and BAKU's
encoder (group norm, FiLM after every block). Parameter names follow torchvision's
``resnet18`` so ImageNet weights load into the full-width network unchanged.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

logger = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BLOCKS_PER_STAGE = 2  # ResNet-18
IMAGENET_WIDTH = 64  # the only base width ImageNet weights exist for
# How many channels share one group when the norm is "group" (LIBERO/BAKU: channels // 16).
CHANNELS_PER_GROUP = 16
# torchvision's ResNet18_Weights.IMAGENET1K_V1 file in the torch hub cache.
IMAGENET_FILE = "resnet18-f37072fd.pth"

FiLMParams = tuple[torch.Tensor, torch.Tensor]  # (gamma, beta), each (N, C)


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d with fixed statistics and affine parameters; torchvision's buffer names.

    Unlike torchvision's, the folded scale and shift take the input's dtype, so bf16 feature
    maps stay bf16 under autocast instead of being promoted to float32 after every conv. Kept
    here rather than imported: importing torchvision for it cost 160 MB of every process.
    """

    def __init__(self, channels: int, eps: float = 1e-5):
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(channels))
        self.register_buffer("bias", torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # BatchNorm2d state dicts (ImageNet weights) carry a counter this module has no use for.
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        shift = self.bias - self.running_mean * scale
        return x * scale.to(x.dtype)[:, None, None] + shift.to(x.dtype)[:, None, None]


def make_norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "frozen_batch":
        # What ACT/FoAM use under ImageNet weights: statistics and affine stay fixed.
        return FrozenBatchNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(max(1, channels // CHANNELS_PER_GROUP), channels)
    raise ValueError(f"norm {kind!r} is not one of 'batch', 'frozen_batch', 'group'")


def film(x: torch.Tensor, params: FiLMParams) -> torch.Tensor:
    """y = (1 + gamma) * x + beta: zero parameters leave the features untouched."""
    gamma, beta = params
    return x * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]


class BasicBlock(nn.Module):
    """torchvision's BasicBlock with a FiLM hook either after bn2 or after the block."""

    def __init__(
        self, in_channels: int, channels: int, stride: int, norm: str, film_placement: str
    ):
        super().__init__()
        self.film_placement = film_placement
        self.conv1 = nn.Conv2d(in_channels, channels, 3, stride, 1, bias=False)
        self.bn1 = make_norm(norm, channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, 1, 1, bias=False)
        self.bn2 = make_norm(norm, channels)
        self.downsample = None
        if stride != 1 or in_channels != channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, channels, 1, stride, bias=False), make_norm(norm, channels)
            )

    def forward(self, x: torch.Tensor, film_params: FiLMParams | None = None) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        if film_params is not None and self.film_placement == "after_bn2":
            y = film(y, film_params)
        y = F.relu(y + identity)
        if film_params is not None and self.film_placement == "after_block":
            y = film(y, film_params)
        return y


class ResNet18(nn.Module):
    """ResNet-18 trunk without pooling or classifier, returning the last stage's feature map.

    Args:
        width: channels of the stem and first stage (64 is torchvision's network); stage s has
            ``width * 2**(s-1)`` channels.
        stages: how many of the four stages to keep; output stride is 4 * 2**(stages-1).
        norm: "batch", "frozen_batch" or "group".
        film_stages: 1-based stages whose blocks take FiLM parameters in ``forward``.
        film_placement: "after_bn2" (FoAM, MT-ACT) or "after_block" (BAKU/LIBERO).
    """

    def __init__(
        self,
        width: int = IMAGENET_WIDTH,
        stages: int = 4,
        norm: str = "batch",
        film_stages: Sequence[int] = (),
        film_placement: str = "after_bn2",
    ):
        super().__init__()
        self.film_stages = tuple(sorted(film_stages))  # forward visits stages in order
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = make_norm(norm, width)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_channels = width
        for stage in range(1, stages + 1):
            channels = width * 2 ** (stage - 1)
            stride = 1 if stage == 1 else 2
            first = BasicBlock(in_channels, channels, stride, norm, film_placement)
            rest = [
                BasicBlock(channels, channels, 1, norm, film_placement)
                for _ in range(BLOCKS_PER_STAGE - 1)
            ]
            self.add_module(f"layer{stage}", nn.ModuleList([first, *rest]))
            in_channels = channels
        self.stages = stages
        self.out_channels = in_channels
        self.stride = 4 * 2 ** (stages - 1)

    @property
    def film_channels(self) -> list[int]:
        """Channels of each FiLM-conditioned block, in forward order."""
        width = self.conv1.out_channels
        return [
            width * 2 ** (stage - 1) for stage in self.film_stages for _ in range(BLOCKS_PER_STAGE)
        ]

    def output_hw(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        """Feature-map size for an input size (each stride-2 layer rounds up)."""
        h, w = image_hw
        for _ in range(int(math.log2(self.stride))):
            h, w = (h + 1) // 2, (w + 1) // 2
        return h, w

    def forward(
        self, x: torch.Tensor, film_params: Sequence[FiLMParams] | None = None
    ) -> torch.Tensor:
        """x: (N, 3, H, W) ImageNet-normalised. film_params: one (gamma, beta) per FiLM block."""
        if film_params is not None and len(film_params) != len(self.film_channels):
            raise ValueError(
                f"got {len(film_params)} FiLM parameter pairs for {len(self.film_channels)} blocks"
            )
        remaining = iter(film_params or ())
        # oneDNN's convolutions and pooling run on NHWC natively: in bf16 on CPU this layout
        # makes the ResNet ~15% faster forward and backward and max-pooling 3x faster.
        x = x.contiguous(memory_format=torch.channels_last)
        x = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        for stage in range(1, self.stages + 1):
            conditioned = film_params is not None and stage in self.film_stages
            for block in getattr(self, f"layer{stage}"):
                x = block(x, next(remaining) if conditioned else None)
        return x


class ImageNormalizer(nn.Module):
    """[0, 1] images to ImageNet mean/std, the convention of every ResNet here."""

    def __init__(self):
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return (images - self.mean) / self.std


class SpatialSoftmax(nn.Module):
    """BAKU's pooling: 1x1 conv to keypoint maps, soft-argmax, Linear to one token.

    Coordinates are built from the feature map's own size, so any image size works.
    """

    def __init__(self, in_channels: int, out_dim: int):
        super().__init__()
        num_keypoints = out_dim // 2
        self.keypoints = nn.Conv2d(in_channels, num_keypoints, 1)
        self.projection = nn.Linear(2 * num_keypoints, out_dim)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        maps = self.keypoints(features)
        n, k, h, w = maps.shape
        attention = maps.flatten(2).float().softmax(-1).view(n, k, h, w)
        ys = torch.linspace(-1, 1, h, device=maps.device)
        xs = torch.linspace(-1, 1, w, device=maps.device)
        expected_x = (attention.sum(2) * xs).sum(-1)
        expected_y = (attention.sum(3) * ys).sum(-1)
        return self.projection(torch.cat([expected_x, expected_y], dim=1).to(features.dtype))


@functools.cache
def notice_once(message: str) -> None:
    """Log a warning the first time a message comes up (models are often built many times)."""
    logger.warning(message)


def imagenet_cache_path() -> Path:
    return Path(torch.hub.get_dir()) / "checkpoints" / IMAGENET_FILE


@functools.cache
def imagenet_resnet18_state(source: str) -> dict[str, torch.Tensor] | None:
    """ResNet-18 weights from a file path or, for "imagenet", torchvision's cache.

    Nothing is downloaded: "imagenet" without a cached file gives None (the caller tells the
    user); a missing explicit path is the caller's mistake and raises.
    """
    if source == "imagenet":
        path = imagenet_cache_path()
        if not path.is_file():
            return None
    else:
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"backbone_weights file {path} does not exist")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(path)
    return torch.load(path, map_location="cpu", weights_only=True)


def load_imagenet_weights(encoder: ResNet18, source: str) -> bool:
    """Copy ResNet-18 weights into ``encoder``; returns whether weights were found.

    Only the stages the encoder keeps are copied; the classifier is ignored.
    """
    state = imagenet_resnet18_state(source)
    if state is None:
        return False
    own = encoder.state_dict()
    wanted = {key: value for key, value in state.items() if key in own}
    missing = sorted(set(own) - set(wanted) - {k for k in own if k.endswith("num_batches_tracked")})
    if missing:
        raise ValueError(f"{source}: not a ResNet-18 state dict, missing {missing[:5]}")
    encoder.load_state_dict(wanted, strict=False)
    return True
