"""A Linear layer for a few input rows and a very wide output, fast on CPU: FoAM's foresight head.

The head maps the gathered query of each sample (B rows of d = 512) to the goal's whole token
map (153,600 values at the paper preset), so its weight is 78 M floats and every product with
it is bound by reading or writing those 315 MB. On the reference CPU (MKL, 2 threads) the
orientation decides the speed:

- forward ``x @ W.T`` (``F.linear``) 71 ms, ``(W @ x.T).T`` 13 ms;
- input gradient ``g @ W`` 59 ms (one reduction over 153,600 that MKL splits poorly), the same
  sum as a batch of 32 partial products 30 ms;
- weight gradient ``g.T @ x`` 37 ms, B rank-1 updates (``addr``) 26 ms.

Elsewhere (GPUs) and for many rows it is ``F.linear``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

_MAX_ROWS = 8  # rank-1 updates beat a matmul for the weight gradient up to about this many
_SPLITS = 32  # partial products of the input gradient (each reads 1/32 of the weight)


class _WideLinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None):
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        out = torch.mm(weight, x.t()).t()
        return out + bias if bias is not None else out.contiguous()

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        grad = grad.contiguous()
        grad_x = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            out_features = weight.shape[0]
            splits = _SPLITS if out_features % _SPLITS == 0 else 1
            parts = grad.view(grad.shape[0], splits, -1).transpose(0, 1)
            grad_x = torch.bmm(parts, weight.view(splits, -1, weight.shape[1])).sum(0)
        if ctx.needs_input_grad[1]:
            grad_weight = torch.outer(grad[0], x[0])
            for row in range(1, x.shape[0]):
                grad_weight.addr_(grad[row], x[row])
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_bias = grad.sum(0)
        return grad_x, grad_weight, grad_bias


def wide_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``F.linear(x, weight, bias)`` for 2-D ``x``, computed for few rows and a wide output."""
    few_rows = x.dim() == 2 and 0 < x.shape[0] <= _MAX_ROWS
    same_dtype = x.dtype == weight.dtype and (bias is None or bias.dtype == weight.dtype)
    if x.device.type != "cpu" or not few_rows or not same_dtype:
        return F.linear(x, weight, bias)
    return _WideLinear.apply(x, weight, bias)
