"""Transformer pieces: DETR/ACT-style post-norm encoder and decoder, the CVAE posterior,
and BAKU's GPT-style causal trunk, plus the fixed position codes they use."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from foam.policy.attention import Dropout, MultiheadAttention, relu_dropout


def sine_position_1d(length: int, dim: int) -> torch.Tensor:
    """(length, dim) sinusoid table of "Attention is all you need" (ACT's CVAE posterior)."""
    position = torch.arange(length, dtype=torch.float32)[:, None]
    steps = torch.arange(0, dim, 2, dtype=torch.float32)
    frequency = torch.exp(steps * (-math.log(10000.0) / dim))
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(position * frequency)
    table[:, 1::2] = torch.cos(position * frequency[: table[:, 1::2].shape[1]])
    return table


def sine_position_2d(
    height: int, width: int, dim: int, device: torch.device | None = None
) -> torch.Tensor:
    """(height*width, dim) DETR sine codes, coordinates normalised to (0, 2*pi], row-major.

    The first half of the channels encodes y, the second half x, as DETR's PositionEmbeddingSine
    (normalize=True) does, so tokens from any feature-map size get comparable codes.
    """
    half = dim // 2
    scale = 2 * math.pi
    eps = 1e-6
    ys = torch.arange(1, height + 1, dtype=torch.float32, device=device) / (height + eps)
    xs = torch.arange(1, width + 1, dtype=torch.float32, device=device) / (width + eps)
    dim_t = torch.arange(half, dtype=torch.float32, device=device)
    dim_t = 10000.0 ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / half)

    def encode(coords: torch.Tensor) -> torch.Tensor:
        angles = coords[:, None] / dim_t
        return torch.stack([angles[:, 0::2].sin(), angles[:, 1::2].cos()], dim=2).flatten(1)

    pos_y = encode(ys * scale)[:, None, :].expand(height, width, half)
    pos_x = encode(xs * scale)[None, :, :].expand(height, width, half)
    return torch.cat([pos_y, pos_x], dim=-1).reshape(height * width, dim)


class FeedForward(nn.Module):
    """Linear -> ReLU -> dropout -> Linear."""

    def __init__(self, d_model: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.linear1 = nn.Linear(d_model, ffn_dim)
        self.linear2 = nn.Linear(ffn_dim, d_model)
        self.dropout = dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear2(relu_dropout(self.linear1(x), self.dropout, self.training))


class EncoderLayer(nn.Module):
    """Post-norm self-attention layer; the position code is added to queries and keys only."""

    def __init__(self, d_model: int, n_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.self_attn = MultiheadAttention(d_model, n_heads, dropout)
        self.ffn = FeedForward(d_model, ffn_dim, dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout = Dropout(dropout)

    def forward(
        self,
        x: torch.Tensor,
        pos: torch.Tensor,
        key_padding_mask: torch.Tensor | None = None,
        n_outputs: int | None = None,
    ) -> torch.Tensor:
        """``n_outputs``: compute only the first n tokens' outputs (the rest still attended to)."""
        k = x + pos
        q, residual = (k, x) if n_outputs is None else (k[:, :n_outputs], x[:, :n_outputs])
        attended = self.self_attn(q, k, x, key_padding_mask=key_padding_mask)
        x = self.norm1(residual + self.dropout(attended))
        return self.norm2(x + self.dropout(self.ffn(x)))


class DecoderLayer(nn.Module):
    """Post-norm decoder layer: query self-attention, cross-attention to memory, FFN."""

    def __init__(self, d_model: int, n_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.self_attn = MultiheadAttention(d_model, n_heads, dropout)
        self.cross_attn = MultiheadAttention(d_model, n_heads, dropout)
        self.ffn = FeedForward(d_model, ffn_dim, dropout)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout = Dropout(dropout)

    def forward(
        self,
        x: torch.Tensor,
        query_pos: torch.Tensor,
        memory: torch.Tensor,
        memory_pos: torch.Tensor,
    ) -> torch.Tensor:
        q = k = x + query_pos
        x = self.norm1(x + self.dropout(self.self_attn(q, k, x)))
        attended = self.cross_attn(x + query_pos, memory + memory_pos, memory)
        x = self.norm2(x + self.dropout(attended))
        return self.norm3(x + self.dropout(self.ffn(x)))


class TransformerEncoder(nn.Module):
    def __init__(self, n_layers: int, d_model: int, n_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.layers = nn.ModuleList(
            EncoderLayer(d_model, n_heads, ffn_dim, dropout) for _ in range(n_layers)
        )

    def forward(
        self,
        x: torch.Tensor,
        pos: torch.Tensor,
        key_padding_mask: torch.Tensor | None = None,
        n_outputs: int | None = None,
    ) -> torch.Tensor:
        """``n_outputs``: return only the first n tokens, skipping the last layer's others."""
        last = len(self.layers) - 1
        for index, layer in enumerate(self.layers):
            x = layer(x, pos, key_padding_mask, n_outputs if index == last else None)
        return x


class TransformerDecoder(nn.Module):
    """Stack of decoder layers whose *last* output is returned (after a final norm).

    ACT built seven layers but read the first one's output (tonyzhaozh/act#10); here every
    layer lies on the path to the output, which the tests check through gradients.
    """

    def __init__(self, n_layers: int, d_model: int, n_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.layers = nn.ModuleList(
            DecoderLayer(d_model, n_heads, ffn_dim, dropout) for _ in range(n_layers)
        )
        self.norm = nn.LayerNorm(d_model)

    def forward(
        self,
        queries: torch.Tensor,
        query_pos: torch.Tensor,
        memory: torch.Tensor,
        memory_pos: torch.Tensor,
    ) -> torch.Tensor:
        x = queries
        for layer in self.layers:
            x = layer(x, query_pos, memory, memory_pos)
        return self.norm(x)


class CVAEPosterior(nn.Module):
    """q(z | [qpos,] a_t..a_t+k): transformer encoder over [CLS, (qpos), actions] -> mu, logvar.

    Padded action steps are masked out of attention; CLS (and qpos) never are.
    """

    def __init__(
        self,
        n_layers: int,
        d_model: int,
        n_heads: int,
        ffn_dim: int,
        dropout: float,
        latent_dim: int,
        state_dim: int,
        action_dim: int,
        chunk_size: int,
        uses_qpos: bool,
    ):
        super().__init__()
        self.cls = nn.Parameter(torch.zeros(1, 1, d_model))
        self.action_proj = nn.Linear(action_dim, d_model)
        self.qpos_proj = nn.Linear(state_dim, d_model) if uses_qpos else None
        self.encoder = TransformerEncoder(n_layers, d_model, n_heads, ffn_dim, dropout)
        self.to_latent = nn.Linear(d_model, 2 * latent_dim)
        n_prefix = 2 if uses_qpos else 1
        table = sine_position_1d(n_prefix + chunk_size, d_model)[None]
        self.register_buffer("pos", table, persistent=False)
        nn.init.normal_(self.cls, std=0.02)

    def forward(
        self, qpos: torch.Tensor, actions: torch.Tensor, action_pad: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        batch = actions.shape[0]
        prefix = [self.cls.expand(batch, -1, -1)]
        if self.qpos_proj is not None:
            prefix.append(self.qpos_proj(qpos)[:, None])
        tokens = torch.cat([*prefix, self.action_proj(actions)], dim=1)
        prefix_pad = torch.zeros(batch, len(prefix), dtype=torch.bool, device=actions.device)
        padding = torch.cat([prefix_pad, action_pad], dim=1)
        # Only CLS is read, so the last layer computes CLS alone (same result, and most of
        # that layer's work is skipped).
        encoded = self.encoder(tokens, self.pos.to(tokens.dtype), padding, n_outputs=1)
        mu, logvar = self.to_latent(encoded[:, 0]).chunk(2, dim=-1)
        return mu, logvar


class CausalSelfAttention(nn.Module):
    def __init__(self, d_model: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads = n_heads
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.attn_dropout = dropout
        self.resid_dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, length, width = x.shape
        heads = self.qkv(x).view(batch, length, 3, self.n_heads, width // self.n_heads)
        q, k, v = heads.permute(2, 0, 3, 1, 4)
        dropout = self.attn_dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=dropout, is_causal=True)
        return self.resid_dropout(self.proj(y.transpose(1, 2).reshape(batch, length, width)))


class GPTBlock(nn.Module):
    """nanoGPT's pre-norm block (BAKU's trunk): causal attention and a 4x GELU MLP."""

    def __init__(self, d_model: int, n_heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model)
        self.attn = CausalSelfAttention(d_model, n_heads, dropout)
        self.norm2 = nn.LayerNorm(d_model)
        self.mlp = nn.Sequential(
            nn.Linear(d_model, ffn_dim),
            nn.GELU(approximate="tanh"),
            nn.Linear(ffn_dim, d_model),
            nn.Dropout(dropout),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class GPTTrunk(nn.Module):
    """Token Linear -> learned positions -> causal blocks -> LayerNorm -> Linear (no bias)."""

    def __init__(
        self,
        n_layers: int,
        token_dim: int,
        d_model: int,
        n_heads: int,
        ffn_dim: int,
        dropout: float,
        max_tokens: int,
    ):
        super().__init__()
        self.token_in = nn.Linear(token_dim, d_model)
        self.pos = nn.Embedding(max_tokens, d_model)
        self.dropout = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(
            GPTBlock(d_model, n_heads, ffn_dim, dropout) for _ in range(n_layers)
        )
        self.norm = nn.LayerNorm(d_model)
        self.out = nn.Linear(d_model, d_model, bias=False)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        positions = torch.arange(tokens.shape[1], device=tokens.device)
        x = self.dropout(self.token_in(tokens) + self.pos(positions))
        for block in self.blocks:
            x = block(x)
        return self.out(self.norm(x))
