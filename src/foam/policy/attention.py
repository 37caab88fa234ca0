"""Multi-head attention and dropout that stay cheap on CPU, where the paper preset trains.

PyTorch's CPU dropout draws each mask element as a separate Bernoulli sample (~8 ns/element on
the 2-core reference machine, against ~0.5 ns for raw random bits), and attention with dropout
takes the math kernel, which keeps the (L, S) probabilities and mask of every head for the
backward pass. At the paper preset (603 encoder tokens, 450 decoder queries, batch 2) that was
about a fifth of a training step and 1.4 GiB of its memory. On CPU, therefore:

- a dropout mask is drawn as 32 random bits per element from a generator seeded by one draw
  from torch's global RNG, and regenerated from that seed in backward instead of stored
  (the feed-forward ReLU and its dropout are one step that stores only its output);
- attention with dropout saves only its inputs and each row's log-sum-exp, and recomputes the
  probabilities in backward (FlashAttention's recomputation): O(L) memory per head, not O(L*S).

Both follow torch's global RNG, so seeding it, or restoring its state on resume, reproduces
every mask. On other devices PyTorch's own kernels are used (fused dropout in SDPA). Without
dropout (evaluation, the cpu preset) attention is ``F.scaled_dot_product_attention``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

_INT64_MIN = -(2**63)
_SEED_HIGH = 2**62
_LANES = 2**32  # a mask element is one int32 lane of the random int64 words


def _draw_seed() -> int:
    return int(torch.randint(_SEED_HIGH, (), dtype=torch.int64))


def _keep_mask(shape: torch.Size, p: float, seed: int) -> tuple[torch.Tensor, float]:
    """(bool mask, True = kept, with P(dropped) = round(p * 2**32) / 2**32; 1 / P(kept)).

    The rate differs from ``p`` by under 2**-33, and the scale uses the exact rate, so the
    output stays unbiased.
    """
    generator = torch.Generator().manual_seed(seed)
    count = math.prod(shape)
    words = torch.empty((count + 1) // 2, dtype=torch.int64)
    words.random_(_INT64_MIN, None, generator=generator)  # all 64 bits uniform
    lanes = words.view(torch.int32)[:count].view(shape)
    dropped = round(p * _LANES)
    return lanes >= dropped - _LANES // 2, _LANES / (_LANES - dropped)


class _Dropout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, p: float, seed: int) -> torch.Tensor:
        keep, scale = _keep_mask(x.shape, p, seed)
        ctx.p, ctx.seed = p, seed
        return x * keep * scale

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        keep, scale = _keep_mask(grad.shape, ctx.p, ctx.seed)
        return grad * keep * scale, None, None


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """``F.dropout`` with a mask drawn cheaply and recomputed in backward on CPU."""
    if not training or p == 0.0:
        return x
    if x.device.type != "cpu":
        return F.dropout(x, p, training=True)
    return _Dropout.apply(x, p, _draw_seed())


class _ReLUDropout(torch.autograd.Function):
    """dropout(relu(x)) saving only its output, which the next layer keeps anyway: the output
    is nonzero exactly where the input was positive and kept."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, p: float, seed: int) -> torch.Tensor:
        keep, scale = _keep_mask(x.shape, p, seed)
        out = x.relu().mul_(keep).mul_(scale)
        ctx.save_for_backward(out)
        ctx.scale = scale
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (out,) = ctx.saved_tensors
        return grad * (out > 0) * ctx.scale, None, None


def relu_dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """``dropout(relu(x))``, the feed-forward activation, in one step that stores one tensor."""
    if not training or p == 0.0:
        return F.relu(x)
    if x.device.type != "cpu":
        return F.dropout(F.relu(x), p, training=True)
    return _ReLUDropout.apply(x, p, _draw_seed())


class Dropout(nn.Module):
    """``nn.Dropout`` on top of :func:`dropout`."""

    def __init__(self, p: float):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout p={p!r} is invalid: need 0 <= p < 1")
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return dropout(x, self.p, self.training)

    def extra_repr(self) -> str:
        return f"p={self.p}"


def _at_least_fp32(dtype: torch.dtype) -> torch.dtype:
    # bf16 scores lose the small probabilities the softmax backward needs.
    return torch.promote_types(dtype, torch.float32)


def _probabilities(
    q: torch.Tensor, k: torch.Tensor, allowed: torch.Tensor | None, lse: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """softmax(q k^T / sqrt(d)), at least float32, and its row log-sum-exp (reused when given)."""
    scores = torch.matmul(q, k.transpose(-2, -1)).to(_at_least_fp32(q.dtype))
    scores.mul_(q.shape[-1] ** -0.5)
    if allowed is not None:
        scores.masked_fill_(~allowed, float("-inf"))
    if lse is None:
        lse = scores.logsumexp(-1, keepdim=True)
    return scores.sub_(lse).exp_(), lse


class _DropoutAttention(torch.autograd.Function):
    """dropout(softmax(q k^T / sqrt(d))) v, keeping q, k, v and the log-sum-exp for backward."""

    @staticmethod
    def forward(ctx, q, k, v, allowed, p: float, seed: int) -> torch.Tensor:
        probs, lse = _probabilities(q, k, allowed, None)
        keep, scale = _keep_mask(probs.shape, p, seed)
        out = torch.matmul(probs.mul_(keep).mul_(scale).to(v.dtype), v)
        ctx.save_for_backward(q, k, v, allowed, lse)
        ctx.p, ctx.seed = p, seed
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        q, k, v, allowed, lse = ctx.saved_tensors
        probs, _ = _probabilities(q, k, allowed, lse)
        keep, scale = _keep_mask(probs.shape, ctx.p, ctx.seed)
        kept = keep * scale
        grad_v = torch.matmul((probs * kept).to(v.dtype).transpose(-2, -1), grad_out)
        grad_probs = torch.matmul(grad_out, v.transpose(-2, -1)).to(probs.dtype).mul_(kept)
        # Softmax backward: dS = P * (dP - sum_j P_j dP_j).
        row = (grad_probs * probs).sum(-1, keepdim=True)
        grad_scores = probs.mul_(grad_probs.sub_(row)).mul_(q.shape[-1] ** -0.5).to(q.dtype)
        grad_q = torch.matmul(grad_scores, k)
        grad_k = torch.matmul(grad_scores.transpose(-2, -1), q)
        return grad_q, grad_k, grad_v, None, None, None


def attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    allowed: torch.Tensor | None = None,
    dropout_p: float = 0.0,
) -> torch.Tensor:
    """Scaled dot-product attention over (B, H, L, d) tensors.

    ``allowed`` is a bool mask broadcastable to (B, H, L, S), True where a query may attend.
    """
    if dropout_p == 0.0 or q.device.type != "cpu":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=allowed, dropout_p=dropout_p)
    return _DropoutAttention.apply(q, k, v, allowed, dropout_p, _draw_seed())


class MultiheadAttention(nn.Module):
    """Batch-first multi-head attention with ``nn.MultiheadAttention``'s parameter names and
    initialisation (in_proj_weight, in_proj_bias, out_proj), running on :func:`attention`.

    ``forward(query, key, value, key_padding_mask)`` returns the attended values only;
    ``key_padding_mask`` is (B, S), True where a key is padding.
    """

    def __init__(self, d_model: int, n_heads: int, dropout: float):
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"n_heads={n_heads} must divide d_model={d_model}")
        self.n_heads = n_heads
        self.dropout = dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d_model, d_model))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * d_model))
        self.out_proj = nn.Linear(d_model, d_model)
        # In nn.MultiheadAttention's order, so a seed gives the same initial weights.
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def _heads(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        batch, length, _ = x.shape
        return F.linear(x, weight, bias).view(batch, length, self.n_heads, -1).transpose(1, 2)

    def forward(
        self,
        query: torch.Tensor,
        key: torch.Tensor,
        value: torch.Tensor,
        key_padding_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        weights = self.in_proj_weight.chunk(3)
        biases = self.in_proj_bias.chunk(3)
        q, k, v = (self._heads(x, w, b) for x, w, b in zip((query, key, value), weights, biases))
        allowed = None if key_padding_mask is None else ~key_padding_mask[:, None, None, :]
        out = attention(q, k, v, allowed, self.dropout if self.training else 0.0)
        batch, length, width = query.shape
        return self.out_proj(out.transpose(1, 2).reshape(batch, length, width))
