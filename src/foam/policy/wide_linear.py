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

:class:`WideLinear` holds such a weight as row blocks of at most 8 M values. The output is the
same; the point is the gradient: a training step that updates each parameter as soon as its
gradient is complete (``foam.train``'s ``step_in_backward``) then never holds more than one
32 MB block of the head's 315 MB gradient at a time, and the allocator never has to find room
for one 315 MB tensor while the backward pass's activations are alive. Its state dict holds one
``weight`` and one ``bias``, as ``nn.Linear``'s does.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

_MAX_ROWS = 8  # rank-1 updates beat a matmul for the weight gradient up to about this many
_SPLITS = 32  # partial products of the input gradient (each reads 1/32 of the weight)
BLOCK_VALUES = 2**23  # WideLinear's largest weight block (32 MiB in float32)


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


class WideLinear(nn.Module):
    """``nn.Linear(in_features, out_features)`` computed by :func:`wide_linear`, its weight and
    bias held as row blocks (``weight_0``, ``bias_0``, ...) of at most ``BLOCK_VALUES`` weights.

    Initialised as ``nn.Linear`` is (the same random draws), and saved and loaded as one
    ``weight`` (out_features, in_features) and one ``bias`` (out_features).
    """

    def __init__(self, in_features: int, out_features: int, block_values: int = BLOCK_VALUES):
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        full = nn.Linear(in_features, out_features)
        self.n_blocks = min(out_features, max(1, math.ceil(full.weight.numel() / block_values)))
        weights = full.weight.detach().tensor_split(self.n_blocks)
        biases = full.bias.detach().tensor_split(self.n_blocks)
        for index, (weight, bias) in enumerate(zip(weights, biases, strict=True)):
            self.register_parameter(f"weight_{index}", nn.Parameter(weight.clone()))
            self.register_parameter(f"bias_{index}", nn.Parameter(bias.clone()))
        self.register_state_dict_post_hook(_join_blocks)
        self.register_load_state_dict_pre_hook(_split_blocks)

    def blocks(self) -> list[tuple[nn.Parameter, nn.Parameter]]:
        return [(getattr(self, f"weight_{i}"), getattr(self, f"bias_{i}"))
                for i in range(self.n_blocks)]

    @property
    def weight(self) -> torch.Tensor:
        """The whole (out_features, in_features) weight, as a new tensor."""
        return torch.cat([weight for weight, _ in self.blocks()])

    @property
    def bias(self) -> torch.Tensor:
        return torch.cat([bias for _, bias in self.blocks()])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        parts = [wide_linear(x, weight, bias) for weight, bias in self.blocks()]
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, " \
               f"blocks={self.n_blocks}"


def _join_blocks(module: WideLinear, state_dict: dict, prefix: str, _metadata) -> None:
    for name in ("weight", "bias"):
        blocks = [state_dict.pop(f"{prefix}{name}_{i}") for i in range(module.n_blocks)]
        state_dict[prefix + name] = torch.cat(blocks).detach()


def _split_blocks(module: WideLinear, state_dict: dict, prefix: str, *_args) -> None:
    # Only a whole weight of the right shape is split; anything else is left for
    # load_state_dict to report as missing or unexpected.
    shapes = {"weight": (module.out_features, module.in_features), "bias": (module.out_features,)}
    for name, shape in shapes.items():
        value = state_dict.get(prefix + name)
        if value is not None and tuple(value.shape) == shape:
            del state_dict[prefix + name]
            for index, block in enumerate(value.tensor_split(module.n_blocks)):
                state_dict[f"{prefix}{name}_{index}"] = block
