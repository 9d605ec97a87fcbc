"""Networks: the smoothed ReLU of Appendix A and the input gradient computed in the forward pass."""
from __future__ import annotations

import pytest
import torch

from coils.networks import MLP, smooth_relu, smooth_relu_slope


def test_smooth_relu_pieces():
    d = 0.5
    z = torch.tensor([-3.0, -1e-9, 0.0, 0.1, 0.25, 0.5, 0.75, 4.0], dtype=torch.float64)
    # 0 for z <= 0, z^2 / (2d) on (0, d), z - d/2 beyond (paper Appendix A)
    expected = torch.tensor([0.0, 0.0, 0.0, 0.01, 0.0625, 0.25, 0.5, 3.75], dtype=torch.float64)
    torch.testing.assert_close(smooth_relu(z, d), expected)
    slope = torch.tensor([0.0, 0.0, 0.0, 0.2, 0.5, 1.0, 1.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(smooth_relu_slope(z, d), slope)


@pytest.mark.parametrize("d", [0.005, 0.3])
def test_smooth_relu_slope_is_its_derivative(d):
    z = torch.linspace(-2 * d, 3 * d, 501, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(smooth_relu(z, d).sum(), z)
    torch.testing.assert_close(smooth_relu_slope(z.detach(), d), grad)
    # continuous at z = d and convex-ish: sigma(z) >= max(0, z - d/2), sigma <= max(0, z)
    s = smooth_relu(z.detach(), d)
    assert torch.all(s >= torch.clamp(z.detach() - d / 2, min=0) - 1e-15)
    assert torch.all(s <= torch.clamp(z.detach(), min=0) + 1e-15)


@pytest.mark.parametrize("activation", ["tanh", "smooth_relu"])
@pytest.mark.parametrize("hidden", [(), (5,), (7, 3, 4), (16, 16)])
def test_forward_with_gradient_matches_autograd(activation, hidden):
    torch.manual_seed(len(hidden) + (activation == "tanh"))
    net = MLP(3, hidden, 1, activation, d=0.2).double()
    x = torch.randn(9, 3, dtype=torch.float64, requires_grad=True)
    values, gradient = net.forward_with_gradient(x)
    assert values.shape == (9,) and gradient.shape == (9, 3)
    torch.testing.assert_close(values, net(x)[:, 0], rtol=1e-13, atol=1e-13)
    (reference,) = torch.autograd.grad(net(x).sum(), x)
    torch.testing.assert_close(gradient, reference, rtol=1e-10, atol=1e-12)


def test_forward_with_gradient_is_differentiable_like_autograds_double_backward():
    """The loss's backward pass through the gradient equals a double backward."""
    torch.manual_seed(0)
    net = MLP(2, (6, 5), 1, "smooth_relu", d=0.3).double()
    x = torch.randn(7, 2, dtype=torch.float64, requires_grad=True)
    weights = list(net.parameters())
    ours = torch.autograd.grad((net.forward_with_gradient(x)[1] ** 2).sum(), weights, materialize_grads=True)
    (gradient,) = torch.autograd.grad(net(x).sum(), x, create_graph=True)
    reference = torch.autograd.grad((gradient ** 2).sum(), weights, materialize_grads=True)
    for a, b in zip(ours, reference):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_forward_with_gradient_of_a_single_linear_layer_is_its_weight():
    net = MLP(4, (), 1, "tanh").double()
    _, gradient = net.forward_with_gradient(torch.randn(5, 4, dtype=torch.float64))
    torch.testing.assert_close(gradient, net.linears[0].weight.detach().expand(5, -1))


def test_forward_with_gradient_needs_one_output():
    with pytest.raises(ValueError, match="one output"):
        MLP(2, (3,), 2, "tanh").forward_with_gradient(torch.zeros(1, 2))


def test_unknown_activation():
    with pytest.raises(ValueError):
        MLP(2, (3,), 1, "sigmoid")
