"""Multi-head attention and dropout that stay cheap on CPU, where the paper preset trains.

PyTorch's CPU dropout draws each mask element as a separate Bernoulli sample (~8 ns/element on
the 2-core reference machine, against ~0.5 ns for raw random bits), and attention with dropout
takes the math kernel, which keeps the (L, S) probabilities and mask of every head for the
backward pass. At the paper preset (603 encoder tokens, 450 decoder queries, batch 2) drawing
masks took 12% of a training step, and the stored maps 1.3 GiB of its peak memory. On CPU:

- a dropout mask is drawn as 16 random bits per element from NumPy's SFC64 generator (twice
  as fast as torch's MT19937) seeded by one draw from torch's global RNG, and kept for
  backward as packed bits (1/16 of a bf16 mask's memory, and far cheaper than drawing again)
  (the feed-forward ReLU and its dropout are one step that stores only its output);
- attention with dropout saves only its inputs (and the mask's bits) and recomputes the
  probabilities in backward (FlashAttention's recomputation): O(L) memory per head, not O(L*S).

Both follow torch's global RNG, so seeding it, or restoring its state on resume, reproduces
every mask. On other devices PyTorch's own kernels are used (fused dropout in SDPA). Without
dropout (evaluation, the cpu preset) attention is ``F.scaled_dot_product_attention``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

_SEED_HIGH = 2**62
_LANES = 2**16  # a mask element is one int16 lane of the random int64 words


def _draw_seed() -> int:
    return int(torch.randint(_SEED_HIGH, (), dtype=torch.int64))


def _draw_keep(shape: torch.Size, p: float, seed: int) -> tuple[torch.Tensor, float]:
    """(bool mask, True = kept; 1 / P(kept)), with P(dropped) = round(p*2**16) / 2**16.

    Sixteen random bits per element halve the generator's time (the generator is serial, and was
    the costliest step of attention with dropout) against 32; the rate moves by at most 2**-17
    (0.1 -> 0.1000061), and the scale uses the rate actually drawn, so outputs stay unbiased.
    """
    count = math.prod(shape)
    words = np.random.SFC64(seed).random_raw((count + 3) // 4)  # all 64 bits uniform
    lanes = torch.from_numpy(words.view(np.int16)[:count]).view(shape)
    dropped = round(p * _LANES)
    # Lanes are uniform over [-2**15, 2**15): exactly LANES - dropped of them reach threshold.
    return lanes >= dropped - _LANES // 2, _LANES / (_LANES - dropped)


def _as_number(keep: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """0/1 in ``dtype``: CPU kernels multiply by a number ~5x faster than by a bool mask, and
    converting through uint8 is ~5x faster than from bool."""
    return keep.view(torch.uint8).to(dtype)


def _pack(keep: torch.Tensor) -> np.ndarray:
    """One bit per element: what backward keeps of a mask."""
    return np.packbits(keep.numpy().reshape(-1))


def _unpack(bits: np.ndarray, shape: torch.Size) -> torch.Tensor:
    keep = np.unpackbits(bits, count=math.prod(shape)).view(np.bool_)
    return torch.from_numpy(keep).view(shape)


def _keep_mask(
    shape: torch.Size, p: float, seed: int, dtype: torch.dtype
) -> tuple[torch.Tensor, float]:
    """(0 = dropped / 1 = kept, in ``dtype``; 1 / P(kept)) for a seed."""
    keep, scale = _draw_keep(shape, p, seed)
    return _as_number(keep, dtype), scale


class _Dropout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, p: float, seed: int) -> torch.Tensor:
        keep, scale = _draw_keep(x.shape, p, seed)
        ctx.bits, ctx.scale = _pack(keep), scale
        return _as_number(keep, x.dtype).mul_(x).mul_(scale)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        keep = _as_number(_unpack(ctx.bits, grad.shape), grad.dtype)
        return keep.mul_(grad).mul_(ctx.scale), None, None


def dropout(x: torch.Tensor, p: float, training: bool) -> torch.Tensor:
    """``F.dropout`` with a mask drawn cheaply and kept as bits for backward on CPU."""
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
        keep, scale = _keep_mask(x.shape, p, seed, x.dtype)
        out = keep.mul_(x.relu()).mul_(scale)
        ctx.save_for_backward(out)
        ctx.scale = scale
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (out,) = ctx.saved_tensors
        # sign(out) is 1 where the unit passed, 0 elsewhere (out >= 0).
        return out.sign().mul_(grad).mul_(ctx.scale), None, None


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


def _probabilities(q: torch.Tensor, k: torch.Tensor, allowed: torch.Tensor | None) -> torch.Tensor:
    """softmax(q k^T / sqrt(d)) in q's dtype (the softmax kernel accumulates in float32)."""
    scores = torch.matmul(q * q.shape[-1] ** -0.5, k.transpose(-2, -1))
    if allowed is not None:
        # An additive bias broadcasts in one vectorised pass; masked_fill with a bool is slow.
        bias = torch.zeros(allowed.shape, dtype=scores.dtype, device=scores.device)
        scores = scores + bias.masked_fill_(~allowed, float("-inf"))
    return torch.softmax(scores, dim=-1)


class _DropoutAttention(torch.autograd.Function):
    """dropout(softmax(q k^T / sqrt(d))) v, keeping only q, k, v for backward.

    Autocast is off inside: the inputs already carry the precision chosen for them, and the
    recomputation in backward must repeat the forward's arithmetic exactly.
    """

    @staticmethod
    def forward(ctx, q, k, v, allowed, p: float, seed: int) -> torch.Tensor:
        with torch.autocast(q.device.type, enabled=False):
            probs = _probabilities(q, k, allowed)
            keep, scale = _draw_keep(probs.shape, p, seed)
            out = torch.matmul(probs.mul_(_as_number(keep, probs.dtype)), v * scale)
        ctx.save_for_backward(q, k, v, allowed)
        ctx.bits, ctx.scale = _pack(keep), scale
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        q, k, v, allowed = ctx.saved_tensors
        with torch.enable_grad(), torch.autocast(q.device.type, enabled=False):
            # Recompute the probabilities with a graph, so autograd's softmax and matmul
            # backward give the query and key gradients.
            q_, k_ = q.detach().requires_grad_(), k.detach().requires_grad_()
            probs = _probabilities(q_, k_, allowed)
            keep, scale = _as_number(_unpack(ctx.bits, probs.shape), probs.dtype), ctx.scale
            grad_v = torch.matmul((probs.detach() * keep).transpose(-2, -1), grad_out).mul_(scale)
            grad_probs = torch.matmul(grad_out * scale, v.transpose(-2, -1)).mul_(keep)
            grad_q, grad_k = torch.autograd.grad(probs, (q_, k_), grad_probs)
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
