"""PolicyCore: the one network behind all five policies, assembling the tokens its config asks for.

Encoder-decoder trunk (FoAM, FoAM w/o FA, Gimg-ACT, MT-ACT), encoder tokens in order:
    [z, qpos, instruction?, observation tokens (cameras side by side), goal tokens?]
and k learned decoder queries -> Linear action head; the foresight head reads the decoder
output at each sample's goal-aligned query.

Causal trunk (BAKU): [instruction prompt?, one token per camera, qpos, action token] -> GPT;
the action token's output -> MLP -> the whole chunk.

Inputs arrive normalised (the wrapper in policy.py owns normalisation); images in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from foam.policy.config import LANGUAGE_EMBEDDING_DIM, PolicyConfig
from foam.policy.transformer import (
    CVAEPosterior,
    GPTTrunk,
    TransformerDecoder,
    TransformerEncoder,
    sine_position_2d,
)
from foam.policy.vision import (
    FiLMParams,
    ImageNormalizer,
    ResNet18,
    SpatialSoftmax,
    imagenet_cache_path,
    load_imagenet_weights,
    notice_once,
)
from foam.policy.wide_linear import WideLinear

OBSERVATION_TYPE, GOAL_TYPE = 0, 1


@dataclass
class CoreOutput:
    """What one forward pass produces (all in normalised units).

    actions: (B, k, action_dim) predicted chunk.
    query_features: (B, k, d_model) decoder output before the heads (None for the causal trunk).
    mu, logvar: (B, latent_dim) CVAE posterior, when actions were given and use_cvae.
    foresight: (B, n_goal_tokens, d_model) predicted goal tokens, when goal_index was given.
    foresight_target: (B, n_goal_tokens, d_model) the goal's tokens after the shared 1x1 conv.
    """

    actions: torch.Tensor
    query_features: torch.Tensor | None = None
    mu: torch.Tensor | None = None
    logvar: torch.Tensor | None = None
    foresight: torch.Tensor | None = None
    foresight_target: torch.Tensor | None = None


def two_layer_mlp(in_dim: int, hidden_dim: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim))


class PolicyCore(nn.Module):
    """The network for any PolicyConfig.

    Args:
        config: what to build.
        load_backbone_weights: copy ``config.backbone_weights`` into the ResNets; off when the
            weights come from a checkpoint anyway, or when building on the meta device.
    """

    def __init__(self, config: PolicyConfig, load_backbone_weights: bool = True):
        super().__init__()
        self.config = config
        features = config.features
        self.image_normalizer = ImageNormalizer()
        self.obs_encoder = self._resnet(film_stages=config.film_stages)
        feature_hw = self.obs_encoder.output_hw(features.image_size)
        self.feature_hw = feature_hw
        self.n_goal_tokens = feature_hw[0] * feature_hw[1] if config.goal_image else 0

        if config.uses_language:
            self.language_proj = (
                nn.Linear(LANGUAGE_EMBEDDING_DIM, config.token_dim)
                if config.language_projection == "linear"
                else two_layer_mlp(LANGUAGE_EMBEDDING_DIM, config.token_dim, config.token_dim)
            )
        if config.film_stages:
            self.film_channels = self.obs_encoder.film_channels
            self.film_generator = nn.Linear(config.token_dim, 2 * sum(self.film_channels))
            # Zero init: FiLM starts as the identity, so pretrained features are kept at step 0.
            nn.init.zeros_(self.film_generator.weight)
            nn.init.zeros_(self.film_generator.bias)

        if config.image_tokens == "feature_map":
            # One 1x1 conv for observation and goal maps alike (the release's input_proj).
            self.input_proj = nn.Conv2d(self.obs_encoder.out_channels, config.token_dim, 1)
        else:
            self.camera_pool = SpatialSoftmax(self.obs_encoder.out_channels, config.token_dim)

        if config.goal_image:
            if config.goal_encoder != "shared":
                self.goal_encoder = self._resnet(film_stages=())
            if config.goal_encoder == "frozen":
                self.goal_encoder.requires_grad_(False)
            self.type_embed = nn.Embedding(2, config.d_model)

        if config.trunk == "encoder_decoder":
            self._build_encoder_decoder()
        else:
            self._build_causal()

        if load_backbone_weights and config.backbone_weights is not None:
            self._load_backbone_weights()
        if config.goal_image and config.goal_encoder == "frozen":
            self.goal_encoder.eval()

    def _resnet(self, film_stages: tuple[int, ...]) -> ResNet18:
        c = self.config
        return ResNet18(
            c.backbone_width, c.backbone_stages, c.backbone_norm, film_stages, c.film_placement
        )

    def _build_encoder_decoder(self):
        c = self.config
        self.qpos_proj = nn.Linear(c.features.state_dim, c.d_model)
        if c.use_cvae:
            self.latent_proj = nn.Linear(c.latent_dim, c.d_model)
            self.posterior = CVAEPosterior(
                c.n_posterior_layers, c.d_model, c.n_heads, c.ffn_dim, c.dropout, c.latent_dim,
                c.features.state_dim, c.features.action_dim, c.features.chunk_size,
                c.posterior_uses_qpos,
            )
        n_vector_tokens = int(c.use_cvae) + 1 + int(c.language_token)
        self.vector_token_pos = nn.Parameter(torch.randn(n_vector_tokens, c.d_model) * 0.02)
        layer_sizes = (c.d_model, c.n_heads, c.ffn_dim, c.dropout)
        self.encoder = TransformerEncoder(c.n_encoder_layers, *layer_sizes)
        self.decoder = TransformerDecoder(c.n_decoder_layers, *layer_sizes)
        self.queries = nn.Embedding(c.features.chunk_size, c.d_model)
        self.action_head = nn.Linear(c.d_model, c.features.action_dim)
        if c.foresight:
            self.foresight_head = WideLinear(c.d_model, self.n_goal_tokens * c.d_model)

    def _build_causal(self):
        c = self.config
        self.qpos_proj = two_layer_mlp(c.features.state_dim, c.token_dim, c.token_dim)
        self.action_token = nn.Parameter(torch.randn(1, 1, c.token_dim) * 0.02)
        n_tokens = int(c.language_token) + len(c.features.cameras) + 2  # + qpos, action token
        self.gpt = GPTTrunk(
            c.n_decoder_layers, c.token_dim, c.d_model, c.n_heads, c.ffn_dim, c.dropout, n_tokens
        )
        chunk_values = c.features.chunk_size * c.features.action_dim
        self.action_head = nn.Sequential(
            nn.Linear(c.d_model, c.d_model), nn.ReLU(),
            nn.Linear(c.d_model, c.d_model), nn.ReLU(),
            nn.Linear(c.d_model, chunk_values),
        )

    def _load_backbone_weights(self):
        c = self.config
        encoders = [self.obs_encoder]
        if c.goal_image and c.goal_encoder != "shared":
            encoders.append(self.goal_encoder)
        found = [load_imagenet_weights(encoder, c.backbone_weights) for encoder in encoders]
        if not all(found):
            message = f"ResNet-18 ImageNet weights not found at {imagenet_cache_path()}: "
            if c.goal_image and c.goal_encoder == "frozen":
                message += (
                    "backbones start random and the frozen goal encoder stays random "
                    "(offline, use goal_encoder='shared' or 'trainable')"
                )
            else:
                message += "backbones start random"
            notice_once(message)

    # Module API -------------------------------------------------------------------------

    def train(self, mode: bool = True) -> PolicyCore:
        super().train(mode)
        if self.config.goal_image and self.config.goal_encoder == "frozen":
            self.goal_encoder.eval()  # frozen means its batch-norm statistics too
        return self

    def backbone_parameters(self) -> list[nn.Parameter]:
        """Trainable ResNet parameters, which get ``config.backbone_lr``."""
        modules = [self.obs_encoder]
        if self.config.goal_image and self.config.goal_encoder == "trainable":
            modules.append(self.goal_encoder)
        return [p for m in modules for p in m.parameters() if p.requires_grad]

    def training_only_parameters(self) -> list[nn.Parameter]:
        """Parameters dropped at inference: the foresight head (policy.md section 2)."""
        return list(self.foresight_head.parameters()) if self.config.foresight else []

    # Forward ----------------------------------------------------------------------------

    def forward(
        self,
        images: torch.Tensor,
        qpos: torch.Tensor,
        instruction: torch.Tensor | None = None,
        goal_image: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
        action_pad: torch.Tensor | None = None,
        goal_index: torch.Tensor | None = None,
        goal_tokens: torch.Tensor | None = None,
    ) -> CoreOutput:
        """images (B, n_cam, 3, H, W) in [0, 1]; qpos (B, state) and actions (B, k, action)
        normalised; instruction (B, 384); goal_image (B, 3, H, W) in [0, 1]; action_pad (B, k)
        True where padded; goal_index (B,) the goal-aligned query. Actions (training) switch
        on the CVAE posterior; goal_index switches on the foresight prediction. goal_tokens
        (from ``encode_goal``) stand in for goal_image, so a rollout encodes its goal once."""
        c = self.config
        batch, n_cameras = images.shape[:2]
        language = self.language_proj(instruction) if c.uses_language else None
        film_params = self._film_params(language) if c.film_stages else None

        if goal_tokens is not None:
            observation_maps = self._encode_observations(images, film_params)
        else:
            observation_maps, goal_maps = self._encode_images(images, goal_image, film_params)
            if c.goal_image:
                goal_tokens = self._goal_tokens(goal_maps)
        if c.trunk == "causal":
            camera_tokens = self.camera_pool(observation_maps).view(batch, n_cameras, -1)
            return self._forward_causal(camera_tokens, qpos, language)
        return self._forward_encoder_decoder(
            observation_maps, goal_tokens, qpos, language, actions, action_pad, goal_index
        )

    def encode_goal(
        self, goal_image: torch.Tensor, instruction: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The goal's tokens (B, n_goal_tokens, d_model), for ``forward(goal_tokens=...)``.

        A goal image is fixed for a whole rollout, so encoding it once saves a ResNet pass per
        control step. In eval mode this equals what ``forward`` computes from ``goal_image``
        (in training mode a shared batch-norm encoder sees other batch statistics).
        """
        c = self.config
        if not c.goal_image:
            raise ValueError(f"policy {c.policy!r} takes no goal image")
        film_params = None
        if c.goal_encoder == "shared" and c.film_stages:
            film_params = self._film_params(self.language_proj(instruction))
        return self._goal_tokens(self._goal_maps(goal_image, film_params))

    def _goal_maps(
        self, goal_image: torch.Tensor, film_params: list[FiLMParams] | None
    ) -> torch.Tensor:
        """The goal's feature map (B, C, h, w) in a pass of its own; FiLM only when shared."""
        c = self.config
        pixels = self.image_normalizer(goal_image)
        if c.goal_encoder == "shared":
            return self.obs_encoder(pixels, film_params)
        with torch.set_grad_enabled(torch.is_grad_enabled() and c.goal_encoder != "frozen"):
            return self.goal_encoder(pixels)

    def _goal_tokens(self, goal_maps: torch.Tensor) -> torch.Tensor:
        return self.input_proj(goal_maps).flatten(2).transpose(1, 2)

    def _encode_observations(
        self, images: torch.Tensor, film_params: list[FiLMParams] | None
    ) -> torch.Tensor:
        n_cameras = images.shape[1]
        pixels = self.image_normalizer(images.flatten(0, 1))
        if film_params is not None:
            # Sample b's FiLM parameters for each of its cameras (rows are sample-major).
            film_params = [
                (gamma.repeat_interleave(n_cameras, 0), beta.repeat_interleave(n_cameras, 0))
                for gamma, beta in film_params
            ]
        return self.obs_encoder(pixels, film_params)

    def _film_params(self, language: torch.Tensor) -> list[FiLMParams]:
        sizes = [2 * channels for channels in self.film_channels]
        params = self.film_generator(language).split(sizes, dim=-1)
        return [tuple(p.chunk(2, dim=-1)) for p in params]

    def _encode_images(
        self,
        images: torch.Tensor,
        goal_image: torch.Tensor | None,
        film_params: list[FiLMParams] | None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Feature maps of the observations (B*n_cam, C, h, w) and the goal (B, C, h, w)."""
        c = self.config
        if not c.goal_image:
            return self._encode_observations(images, film_params), None
        if goal_image is None:
            raise ValueError(f"policy {c.policy!r} is goal-conditioned: it needs a goal_image")
        if c.goal_encoder != "shared":
            return self._encode_observations(images, film_params), self._goal_maps(goal_image, None)
        # One pass for both (one batch-norm batch), each goal FiLM-conditioned on its own
        # sample's instruction.
        batch, n_cameras = images.shape[:2]
        frames = torch.cat([images.flatten(0, 1), goal_image])
        both_film = None
        if film_params is not None:
            camera_rows = torch.arange(batch, device=images.device).repeat_interleave(n_cameras)
            rows = torch.cat([camera_rows, torch.arange(batch, device=images.device)])
            both_film = [(gamma[rows], beta[rows]) for gamma, beta in film_params]
        maps = self.obs_encoder(self.image_normalizer(frames), both_film)
        return maps[: batch * n_cameras], maps[batch * n_cameras :]

    def _forward_encoder_decoder(
        self, observation_maps, goal_tokens, qpos, language, actions, action_pad, goal_index
    ) -> CoreOutput:
        c = self.config
        batch, d = qpos.shape[0], c.d_model
        h, w = self.feature_hw
        n_cameras = observation_maps.shape[0] // batch

        mu = logvar = None
        vector_tokens = []
        if c.use_cvae:
            if actions is not None:
                if action_pad is None:
                    action_pad = actions.new_zeros(actions.shape[:2], dtype=torch.bool)
                mu, logvar = self.posterior(qpos, actions, action_pad)
                z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
            else:
                z = qpos.new_zeros(batch, c.latent_dim)
            vector_tokens.append(self.latent_proj(z))
        vector_tokens.append(self.qpos_proj(qpos))
        if c.language_token:
            vector_tokens.append(language)

        # Cameras side by side along the width, as ACT does, so one 2-D code spans them all.
        obs = self.input_proj(observation_maps).view(batch, n_cameras, d, h, w)
        obs_tokens = obs.permute(0, 3, 1, 4, 2).reshape(batch, h * n_cameras * w, d)
        obs_pos = sine_position_2d(h, n_cameras * w, d, obs.device)
        tokens = [torch.stack(vector_tokens, dim=1), obs_tokens]
        positions = [self.vector_token_pos, obs_pos]
        if c.goal_image:
            tokens.append(goal_tokens)
            positions[1] = obs_pos + self.type_embed.weight[OBSERVATION_TYPE]
            goal_pos = sine_position_2d(h, w, d, obs.device)
            positions.append(goal_pos + self.type_embed.weight[GOAL_TYPE])

        memory_input = torch.cat(tokens, dim=1)
        memory_pos = torch.cat(positions, dim=0)[None].to(memory_input.dtype)
        memory = self.encoder(memory_input, memory_pos)
        query_pos = self.queries.weight[None].to(memory.dtype)
        queries = torch.zeros_like(query_pos).expand(batch, -1, -1)
        query_features = self.decoder(queries, query_pos, memory, memory_pos)
        output = CoreOutput(
            actions=self.action_head(query_features),
            query_features=query_features,
            mu=mu,
            logvar=logvar,
        )

        if c.foresight and goal_index is not None:
            # Gather the goal-aligned query first: the release projected all k queries to
            # n_goal_tokens*d values each and kept one.
            selected = query_features[torch.arange(batch, device=goal_index.device), goal_index]
            # In float32 even under autocast: a few rows against the head's n_goal_tokens*d x d
            # weight (78 M at the paper preset) are bound by reading that weight, and casting
            # it to bf16 and its gradient back each step cost more than the product itself.
            with torch.autocast(selected.device.type, enabled=False):
                foresight = self.foresight_head(selected.float())
            output.foresight = foresight.view(batch, self.n_goal_tokens, d)
            output.foresight_target = goal_tokens
        return output

    def _forward_causal(self, camera_tokens, qpos, language) -> CoreOutput:
        c = self.config
        batch = qpos.shape[0]
        action_token = self.action_token.expand(batch, -1, -1).to(camera_tokens.dtype)
        tokens = [camera_tokens, self.qpos_proj(qpos)[:, None], action_token]
        if c.language_token:
            tokens.insert(0, language[:, None])
        features = self.gpt(torch.cat(tokens, dim=1))[:, -1]
        chunk = self.action_head(features)
        return CoreOutput(actions=chunk.view(batch, c.features.chunk_size, c.features.action_dim))
