"""The CPU attention and dropout: same maths as PyTorch's, masks from the global RNG."""

import pytest
import torch

from foam.policy.attention import (
    Dropout,
    MultiheadAttention,
    _DropoutAttention,
    _keep_mask,
    attention,
    dropout,
    relu_dropout,
)

torch.set_num_threads(1)


def test_without_dropout_it_is_nn_multihead_attention():
    torch.manual_seed(0)
    reference = torch.nn.MultiheadAttention(16, 4, batch_first=True)
    torch.manual_seed(0)
    mine = MultiheadAttention(16, 4, dropout=0.0)
    # Same names and, from the same seed, the same initial weights.
    assert list(mine.state_dict()) == list(reference.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(mine.state_dict().values(),
                                                 reference.state_dict().values()))
    query, memory = torch.randn(3, 5, 16), torch.randn(3, 7, 16)
    padding = torch.zeros(3, 7, dtype=torch.bool)
    padding[1, 4:] = True
    expected = reference(query, memory, memory, key_padding_mask=padding, need_weights=False)[0]
    assert torch.allclose(mine(query, memory, memory, padding), expected, atol=1e-6)


def _inputs(dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, 2, 4, 3, generator=g, dtype=dtype, requires_grad=True)
    k = torch.randn(2, 2, 6, 3, generator=g, dtype=dtype, requires_grad=True)
    v = torch.randn(2, 2, 6, 3, generator=g, dtype=dtype, requires_grad=True)
    allowed = torch.ones(2, 1, 1, 6, dtype=torch.bool)
    allowed[0, ..., 4:] = False
    return q, k, v, allowed


def test_dropout_attention_is_softmax_dropout_matmul_with_its_mask():
    q, k, v, allowed = _inputs()
    keep, scale = _keep_mask(torch.Size([2, 2, 4, 6]), 0.3, 1234, torch.float64)
    assert set(keep.unique().tolist()) == {0.0, 1.0}
    scores = (q @ k.transpose(-2, -1) / 3**0.5).masked_fill(~allowed, float("-inf"))
    expected = (scores.softmax(-1) * keep * scale) @ v
    found = _DropoutAttention.apply(q, k, v, allowed, 0.3, 1234)
    assert torch.allclose(found, expected, atol=1e-12)


def test_dropout_attention_gradients_match_finite_differences():
    q, k, v, allowed = _inputs()
    assert torch.autograd.gradcheck(
        lambda q, k, v: _DropoutAttention.apply(q, k, v, allowed, 0.3, 1234), (q, k, v)
    )


def test_dropout_attention_in_bf16_stays_close_to_fp32():
    q, k, v, allowed = (x.detach().float() if x.dtype != torch.bool else x for x in _inputs())
    expected = _DropoutAttention.apply(q, k, v, allowed, 0.1, 7)
    found = _DropoutAttention.apply(q.bfloat16(), k.bfloat16(), v.bfloat16(), allowed, 0.1, 7)
    assert found.dtype == torch.bfloat16
    assert torch.allclose(found.float(), expected, atol=0.05)


def test_masks_follow_the_global_rng():
    q, k, v, allowed = (x.detach() for x in _inputs())
    torch.manual_seed(3)
    first = attention(q, k, v, allowed, dropout_p=0.5), dropout(v, 0.5, training=True)
    torch.manual_seed(3)
    again = attention(q, k, v, allowed, dropout_p=0.5), dropout(v, 0.5, training=True)
    assert all(torch.equal(a, b) for a, b in zip(first, again))
    assert not torch.equal(first[1], dropout(v, 0.5, training=True))


def test_dropout_rate_scale_and_gradient():
    x = torch.ones(400, 500, requires_grad=True)
    y = dropout(x, 0.1, training=True)
    dropped = (y == 0).float().mean().item()
    assert dropped == pytest.approx(0.1, abs=0.005)
    assert y.mean().item() == pytest.approx(1.0, abs=0.01)  # unbiased
    y.sum().backward()
    assert torch.equal(x.grad, y.detach())  # d(mask * x * scale)/dx = mask * scale
    assert dropout(x, 0.1, training=False) is x
    module = Dropout(0.1).eval()
    assert module(x) is x
    with pytest.raises(ValueError, match="dropout"):
        Dropout(1.0)


def test_relu_dropout_is_dropout_of_relu_and_stores_only_its_output():
    x = torch.randn(300, 400, requires_grad=True)
    torch.manual_seed(5)
    found = relu_dropout(x, 0.2, training=True)
    torch.manual_seed(5)
    expected = dropout(torch.relu(x), 0.2, training=True)
    assert torch.equal(found, expected)
    found.backward(torch.ones_like(found))
    x2 = x.detach().clone().requires_grad_(True)
    torch.manual_seed(5)
    dropout(torch.relu(x2), 0.2, training=True).backward(torch.ones_like(found))
    assert torch.equal(x.grad, x2.grad)
    assert torch.equal(relu_dropout(x, 0.2, training=False), torch.relu(x))
