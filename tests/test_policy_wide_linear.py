"""The foresight head's wide Linear equals F.linear in value and gradient."""

import pytest
import torch
import torch.nn.functional as F

from foam.policy.wide_linear import WideLinear, wide_linear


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


def test_blocked_head_is_nn_linear_in_init_value_gradient_and_state_dict():
    torch.manual_seed(0)
    reference = torch.nn.Linear(6, 1000)
    torch.manual_seed(0)
    head = WideLinear(6, 1000, block_values=1500)  # 4 blocks of 250 rows
    assert head.n_blocks == 4 and len(list(head.parameters())) == 8
    assert torch.equal(head.weight, reference.weight) and torch.equal(head.bias, reference.bias)
    x = torch.randn(2, 6)
    found, expected = head(x), reference(x)
    assert torch.allclose(found, expected, atol=1e-6)
    found.square().sum().backward()
    expected.square().sum().backward()
    grad = torch.cat([weight.grad for weight, _ in head.blocks()])
    assert torch.allclose(grad, reference.weight.grad, atol=1e-5)

    state = torch.nn.Sequential(head).state_dict()
    assert {k: tuple(v.shape) for k, v in state.items()} == {"0.weight": (1000, 6), "0.bias": (1000,)}
    torch.manual_seed(1)
    other = torch.nn.Sequential(WideLinear(6, 1000, block_values=1500))
    other.load_state_dict(state)
    assert torch.equal(other[0].weight, reference.weight)
    with pytest.raises(RuntimeError, match="size mismatch|Missing key"):
        other.load_state_dict({"0.weight": torch.zeros(999, 6), "0.bias": torch.zeros(1000)})
