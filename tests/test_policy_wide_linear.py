"""The foresight head's wide Linear equals F.linear in value and gradient."""

import pytest
import torch
import torch.nn.functional as F

from foam.policy.wide_linear import wide_linear


@pytest.mark.parametrize("rows, out_features", [(1, 64), (2, 96), (3, 50), (8, 64)])
def test_values_and_gradients_equal_f_linear(rows, out_features):
    g = torch.Generator().manual_seed(rows)
    x = torch.randn(rows, 7, generator=g, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(out_features, 7, generator=g, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(out_features, generator=g, dtype=torch.float64, requires_grad=True)
    upstream = torch.randn(rows, out_features, generator=g, dtype=torch.float64)
    found = wide_linear(x, weight, bias)
    grads = torch.autograd.grad((found * upstream).sum(), (x, weight, bias))
    expected = F.linear(x, weight, bias)
    expected_grads = torch.autograd.grad((expected * upstream).sum(), (x, weight, bias))
    assert torch.allclose(found, expected, atol=1e-12)
    for a, b in zip(grads, expected_grads):
        assert torch.allclose(a, b, atol=1e-12)


def test_gradcheck_without_bias():
    x = torch.randn(2, 5, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(64, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, w: wide_linear(x, w, None), (x, weight))
