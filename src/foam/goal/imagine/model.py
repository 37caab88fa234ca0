"""The imagination models on diffusers' InstructPix2Pix machinery.

Both models share one interface, so training, generation and evaluation do not care which:

- :class:`SmallImaginer`, trained from scratch here: a ``UNet2DConditionModel`` whose input is
  the noisy goal concatenated with the first frame (InstructPix2Pix's extra input channels),
  conditioned on the MiniLM instruction embedding twice — as the cross-attention context of
  its low-resolution blocks and, projected, added to the timestep embedding (so every ResNet
  block sees the instruction; the sibling tasks differ only there). In ``latent`` space a small
  ``AutoencoderKL`` trained here first maps frames to 4x smaller latents; ``regression`` is the
  deterministic baseline (same UNet, first frame in, goal out, one pass).
- :class:`PretrainedImaginer`: a full InstructPix2Pix checkpoint
  (``StableDiffusionInstructPix2PixPipeline``): its UNet is fine-tuned, its VAE, CLIP text
  encoder and tokenizer are used as they are, and its own pipeline samples.

Images cross the interface as uint8 (N, H, W, 3); inside, pixels are in [-1, 1].
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from foam.errors import CHECKPOINT_FIX, InputFileError, reading
from foam.goal.imagine.config import ImagineConfig

CONFIG_FILE = "config.json"
INSTRUCTIONS_FILE = "instructions.safetensors"
ENCODE_BATCH = 16


def to_pixels(images: np.ndarray) -> torch.Tensor:
    """uint8 (N, H, W, 3) -> float (N, 3, H, W) in [-1, 1]."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div(127.5).sub(1)


def to_images(pixels: torch.Tensor) -> np.ndarray:
    """float (N, 3, H, W) in [-1, 1] -> uint8 (N, H, W, 3)."""
    return pixels.add(1).mul(127.5).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()


def _guided(noise_full: torch.Tensor, noise_image: torch.Tensor, noise_none: torch.Tensor,
            image_guidance: float, text_guidance: float) -> torch.Tensor:
    """InstructPix2Pix's two-way classifier-free guidance."""
    return (noise_none + image_guidance * (noise_image - noise_none)
            + text_guidance * (noise_full - noise_image))


def drop_conditioning(sources: torch.Tensor, text: torch.Tensor, null_text: torch.Tensor, p: float,
                      generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """InstructPix2Pix's conditioning dropout: the text alone, the image alone and both are
    each dropped with probability ``p`` (text to ``null_text``, image to zeros), so the sampler
    can guide by each."""
    draw = torch.rand(len(sources), generator=generator)
    drop_text = (draw < p) | ((draw >= 2 * p) & (draw < 3 * p))
    drop_image = (draw >= p) & (draw < 3 * p)
    text = torch.where(drop_text[:, None, None], null_text.expand_as(text), text)
    sources = torch.where(drop_image[:, None, None, None], torch.zeros_like(sources), sources)
    return sources, text


def denoising_loss(denoise, scheduler, sources: torch.Tensor, targets: torch.Tensor, text: torch.Tensor,
                   generator: torch.Generator) -> torch.Tensor:
    """InstructPix2Pix's objective: noise the goal at a random timestep, predict the noise (or
    the velocity) from it and the first frame concatenated; ``denoise(sample, t, text)``."""
    noise = torch.randn(targets.shape, generator=generator)
    timesteps = torch.randint(0, scheduler.config.num_train_timesteps, (len(targets),), generator=generator)
    noisy = scheduler.add_noise(targets, noise, timesteps)
    prediction = denoise(torch.cat([noisy, sources], 1), timesteps, text).float()
    wanted = noise if scheduler.config.prediction_type == "epsilon" else \
        scheduler.get_velocity(targets, noise, timesteps)
    return F.mse_loss(prediction, wanted)


class SmallImaginer(torch.nn.Module):
    """The from-scratch model (see the module docstring)."""

    def __init__(self, config: ImagineConfig, instructions=None):
        from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel

        from foam.policy.language import EMBEDDING_DIM, InstructionTable

        super().__init__()
        self.config = config
        self.instructions = instructions if instructions is not None else InstructionTable()
        torch.manual_seed(config.seed)  # the same config builds the same initial weights
        self.vae = None
        channels = 3
        if config.space == "latent":
            levels = len(config.vae_channels)
            self.vae = AutoencoderKL(
                in_channels=3, out_channels=3, latent_channels=config.latent_channels,
                down_block_types=("DownEncoderBlock2D",) * levels,
                up_block_types=("UpDecoderBlock2D",) * levels,
                block_out_channels=config.vae_channels, layers_per_block=1, norm_num_groups=8,
                sample_size=config.image_size[0], mid_block_add_attention=False, scaling_factor=1.0)
            channels = config.latent_channels
        plain = len(config.channels) - config.attention_levels
        self.unet = UNet2DConditionModel(
            sample_size=tuple(s // config.downsample for s in config.image_size),
            in_channels=channels * (2 if config.kind == "diffusion" else 1), out_channels=channels,
            block_out_channels=config.channels, layers_per_block=1, norm_num_groups=8,
            down_block_types=("DownBlock2D",) * plain + ("CrossAttnDownBlock2D",) * config.attention_levels,
            up_block_types=("CrossAttnUpBlock2D",) * config.attention_levels + ("UpBlock2D",) * plain,
            cross_attention_dim=EMBEDDING_DIM, attention_head_dim=8,
            class_embed_type="projection", projection_class_embeddings_input_dim=EMBEDDING_DIM)
        self.scheduler = DDPMScheduler(num_train_timesteps=config.train_timesteps,
                                       beta_schedule="squaredcos_cap_v2", clip_sample=False,
                                       prediction_type=config.prediction)

    # -- encoding (training precomputes these once; the VAE is frozen by then) --

    @torch.no_grad()
    def encode_images(self, images: np.ndarray) -> torch.Tensor:
        """What the UNet sees of frames: VAE latent means (scaled) or the pixels themselves."""
        pixels = to_pixels(images)
        if self.vae is None:
            return pixels
        chunks = [self.vae.encode(chunk).latent_dist.mean for chunk in pixels.split(ENCODE_BATCH)]
        return torch.cat(chunks) * self.vae.config.scaling_factor

    @torch.no_grad()
    def decode(self, encoded: torch.Tensor) -> np.ndarray:
        if self.vae is None:
            return to_images(encoded)
        chunks = [self.vae.decode(chunk / self.vae.config.scaling_factor).sample
                  for chunk in encoded.split(ENCODE_BATCH)]
        return to_images(torch.cat(chunks))

    def encode_text(self, instructions: Sequence[str]) -> torch.Tensor:
        """(N, 1, 384) MiniLM embeddings (the cross-attention context)."""
        return torch.from_numpy(self.instructions.stack(list(instructions))).unsqueeze(1)

    def denoiser_parameters(self) -> list[torch.nn.Parameter]:
        return list(self.unet.parameters())

    # -- the VAE phase --

    def vae_loss(self, pixels: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, dict]:
        posterior = self.vae.encode(pixels).latent_dist
        sample = posterior.mean + posterior.std * torch.randn(posterior.mean.shape, generator=generator)
        reconstruction = self.vae.decode(sample).sample.float()
        l1 = F.l1_loss(reconstruction, pixels)
        kl = posterior.kl().float().mean() / pixels[0].numel()
        return l1 + self.config.vae_kl_weight * kl, {"l1": l1.item(), "kl": kl.item()}

    @torch.no_grad()
    def set_latent_scale(self, images: np.ndarray) -> float:
        """Scale latents to unit variance (Stable Diffusion's ``scaling_factor``, measured)."""
        self.vae.register_to_config(scaling_factor=1.0)
        std = float(self.encode_images(images).std())
        self.vae.register_to_config(scaling_factor=1.0 / max(std, 1e-6))
        return self.vae.config.scaling_factor

    # -- the denoiser --

    def _unet(self, sample: torch.Tensor, timesteps: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        return self.unet(sample, timesteps, text, class_labels=text[:, 0]).sample

    def loss(self, sources: torch.Tensor, targets: torch.Tensor, text: torch.Tensor,
             generator: torch.Generator) -> torch.Tensor:
        if self.config.kind == "regression":
            timesteps = torch.zeros(len(sources), dtype=torch.long)
            return F.l1_loss(self._unet(sources, timesteps, text).float(), targets)
        sources, text = drop_conditioning(sources, text, torch.zeros_like(text[:1]),
                                          self.config.conditioning_dropout, generator)
        return denoising_loss(self._unet, self.scheduler, sources, targets, text, generator)

    @torch.no_grad()
    def generate(self, images: np.ndarray, instructions: Sequence[str], seeds: Sequence[int],
                 steps: int | None = None, image_guidance: float | None = None,
                 text_guidance: float | None = None) -> np.ndarray:
        """Imagined goals, uint8 (N, H, W, 3) at the model's size; ``seeds`` one per image;
        sampling steps and guidance scales default to the config's."""
        from diffusers import DDIMScheduler

        from foam.data.dataset import resize_frames

        images = resize_frames(np.asarray(images), self.config.image_size)
        sources, text = self.encode_images(images), self.encode_text(instructions)
        if self.config.kind == "regression":
            return self.decode(self._unet(sources, torch.zeros(len(sources), dtype=torch.long), text))
        scheduler = DDIMScheduler.from_config(self.scheduler.config)
        scheduler.set_timesteps(steps or self.config.sample_steps)
        latents = torch.cat([torch.randn((1, *sources.shape[1:]), generator=torch.Generator().manual_seed(int(s)))
                             for s in seeds])
        none_image, none_text = torch.zeros_like(sources), torch.zeros_like(text)
        conditions = torch.cat([sources, sources, none_image])
        contexts = torch.cat([text, none_text, none_text])
        for t in scheduler.timesteps:
            inputs = torch.cat([torch.cat([latents] * 3), conditions], 1)
            full, image_only, none = self._unet(inputs, t.expand(len(inputs)), contexts).chunk(3)
            noise = _guided(full, image_only, none, image_guidance or self.config.image_guidance,
                            text_guidance or self.config.text_guidance)
            latents = scheduler.step(noise, t, latents).prev_sample
        return self.decode(latents)

    # -- files --

    def save(self, directory: Path) -> None:
        self.config.save(directory / CONFIG_FILE)
        self.unet.save_pretrained(directory / "unet")
        if self.vae is not None:
            self.vae.save_pretrained(directory / "vae")
        self.instructions.save(directory / INSTRUCTIONS_FILE)

    @classmethod
    def load(cls, directory: Path, config: ImagineConfig) -> SmallImaginer:
        from diffusers import AutoencoderKL, UNet2DConditionModel

        from foam.policy.language import InstructionTable

        model = cls(config, InstructionTable.load(directory / INSTRUCTIONS_FILE))
        with reading(directory / "unet", CHECKPOINT_FIX):
            model.unet = UNet2DConditionModel.from_pretrained(directory / "unet")
        if model.vae is not None:
            with reading(directory / "vae", CHECKPOINT_FIX):
                model.vae = AutoencoderKL.from_pretrained(directory / "vae")
        return model


class PretrainedImaginer(torch.nn.Module):
    """A full InstructPix2Pix checkpoint, fine-tuned (its UNet) on our pairs."""

    def __init__(self, config: ImagineConfig, source: str | Path | None = None):
        from diffusers import StableDiffusionInstructPix2PixPipeline

        super().__init__()
        self.config = config
        source = source or config.pretrained
        where = Path(source)
        if where.exists() and not (where / "model_index.json").is_file():
            raise InputFileError(where, "is not an InstructPix2Pix checkpoint (no model_index.json)",
                                 "give the folder of a full pipeline, e.g. timbrooks/instruct-pix2pix")
        with reading(source, "give a full InstructPix2Pix pipeline folder or Hub id"):
            self.pipeline = StableDiffusionInstructPix2PixPipeline.from_pretrained(
                source, safety_checker=None, feature_extractor=None, requires_safety_checker=False)
        self.pipeline.set_progress_bar_config(disable=True)
        self.unet = self.pipeline.unet
        self.vae = self.pipeline.vae
        self.scheduler = self.pipeline.scheduler
        for module in (self.vae, self.pipeline.text_encoder):
            module.requires_grad_(False)

    @torch.no_grad()
    def encode_images(self, images: np.ndarray) -> torch.Tensor:
        from foam.data.dataset import resize_frames

        pixels = to_pixels(resize_frames(np.asarray(images), self.config.image_size))
        return torch.cat([self.vae.encode(chunk).latent_dist.mode()
                          for chunk in pixels.split(ENCODE_BATCH)]) * self.vae.config.scaling_factor

    @torch.no_grad()
    def encode_text(self, instructions: Sequence[str]) -> torch.Tensor:
        tokenizer = self.pipeline.tokenizer
        tokens = tokenizer(list(instructions), padding="max_length", truncation=True,
                           max_length=tokenizer.model_max_length, return_tensors="pt").input_ids
        return self.pipeline.text_encoder(tokens)[0]

    def denoiser_parameters(self) -> list[torch.nn.Parameter]:
        return list(self.unet.parameters())

    def loss(self, sources: torch.Tensor, targets: torch.Tensor, text: torch.Tensor,
             generator: torch.Generator) -> torch.Tensor:
        sources, text = drop_conditioning(sources, text, self.encode_text([""]),
                                          self.config.conditioning_dropout, generator)
        return denoising_loss(lambda x, t, c: self.unet(x, t, c).sample, self.scheduler, sources, targets,
                              text, generator)

    @torch.no_grad()
    def generate(self, images: np.ndarray, instructions: Sequence[str], seeds: Sequence[int],
                 steps: int | None = None, image_guidance: float | None = None,
                 text_guidance: float | None = None) -> np.ndarray:
        from foam.data.dataset import resize_frames

        images = resize_frames(np.asarray(images), self.config.image_size)
        results = []
        for image, instruction, seed in zip(images, instructions, seeds, strict=True):
            output = self.pipeline(
                instruction, image=to_pixels(image[None]).add(1).div(2),
                num_inference_steps=steps or self.config.sample_steps,
                image_guidance_scale=image_guidance or self.config.image_guidance,
                guidance_scale=text_guidance or self.config.text_guidance,
                generator=torch.Generator().manual_seed(int(seed)), output_type="np")
            results.append(np.clip(np.round(output.images[0] * 255), 0, 255).astype(np.uint8))
        return np.stack(results)

    def save(self, directory: Path) -> None:
        self.config.save(directory / CONFIG_FILE)
        self.pipeline.save_pretrained(directory / "pipeline")

    @classmethod
    def load(cls, directory: Path, config: ImagineConfig) -> PretrainedImaginer:
        return cls(config, directory / "pipeline")


Imaginer = SmallImaginer | PretrainedImaginer


def build_imaginer(config: ImagineConfig, instructions: Sequence[str] = ()) -> Imaginer:
    if config.pretrained is not None:
        return PretrainedImaginer(config)
    from foam.policy.language import InstructionTable

    return SmallImaginer(config, InstructionTable.build(instructions))


def read_config(directory: Path) -> ImagineConfig:
    path = directory / CONFIG_FILE
    if not directory.is_dir() or not path.exists():
        raise InputFileError(directory, "is not an imagination checkpoint folder (no config.json)",
                             "give a `foam imagine train` output folder or one of its checkpoints")
    with reading(path, CHECKPOINT_FIX):
        return ImagineConfig.from_dict(json.loads(path.read_text()))


def resolve_checkpoint(model: str | Path) -> Path:
    """A checkpoint folder, or a training folder's ``checkpoints/last``, checked (a missing,
    damaged or foreign folder is a one-line error)."""
    from foam import evaluate

    path = Path(model)
    if not path.exists():
        raise InputFileError(path, "does not exist", "give a `foam imagine train` output folder or checkpoint")
    try:
        path = evaluate.resolve_checkpoint(path)  # the policy runs' layout: checkpoints/last
    except FileNotFoundError:
        pass  # read_config names the folder as no imagination checkpoint
    read_config(path)
    return path.resolve()


def load_imaginer(directory: str | Path) -> Imaginer:
    """A checkpoint folder, or a training folder (its ``checkpoints/last``)."""
    directory = resolve_checkpoint(directory)
    config = read_config(directory)
    kind = PretrainedImaginer if config.pretrained is not None else SmallImaginer
    model = kind.load(directory, config)
    model.eval()
    return model
