"""mellowmax and boltzmann_softmax against float64 references and their invariants."""

import math

import pytest
import torch

from torchrl_cdpp import boltzmann_softmax, mellowmax


def mellowmax_reference(x: torch.Tensor, eta: float) -> torch.Tensor:
    """The textbook definition (eq. 13) in float64: (log(mean(exp(eta x)))) / eta."""
    x = x.double()
    return torch.log(torch.exp(eta * x).mean(-1)) / eta


def boltzmann_reference(x: torch.Tensor, eta: float) -> torch.Tensor:
    x = x.double()
    w = torch.exp(eta * x)
    return (w * x).sum(-1) / w.sum(-1)


@pytest.mark.parametrize("eta", [1e-3, 0.05, 0.5, 5.0])
def test_mellowmax_matches_float64_reference(eta):
    x = torch.randn(64, 31) * 3
    torch.testing.assert_close(
        mellowmax(x, eta).double(), mellowmax_reference(x, eta), rtol=1e-5, atol=1e-5
    )


@pytest.mark.parametrize("eta", [1e-3, 0.05, 0.5, 5.0])
def test_boltzmann_matches_float64_reference(eta):
    x = torch.randn(64, 31) * 3
    torch.testing.assert_close(
        boltzmann_softmax(x, eta).double(), boltzmann_reference(x, eta), rtol=1e-5, atol=1e-5
    )


@pytest.mark.parametrize("op", [mellowmax, boltzmann_softmax])
def test_finite_for_large_eta_times_x(op):
    # |eta * x| in the thousands overflows a naive exp in float32 (and float64 past ~709).
    x = torch.tensor([[3000.0, -2500.0, 1000.0], [-4000.0, -4100.0, -3900.0]])
    out = op(x, eta=1.0)
    assert torch.isfinite(out).all()
    assert torch.allclose(out, x.max(-1).values, atol=2.0)


@pytest.mark.parametrize("op", [mellowmax, boltzmann_softmax])
def test_between_mean_and_max(op):
    x = torch.randn(128, 31, dtype=torch.float64) * 10
    for eta in (1e-4, 0.05, 1.0, 100.0):
        out = op(x, eta)
        assert (out >= x.mean(-1) - 1e-9).all()
        assert (out <= x.amax(-1) + 1e-9).all()


@pytest.mark.parametrize("op", [mellowmax, boltzmann_softmax])
def test_limits_mean_and_max(op):
    x = torch.randn(16, 31, dtype=torch.float64)
    torch.testing.assert_close(op(x, 1e-8), x.mean(-1), atol=1e-6, rtol=0)
    torch.testing.assert_close(op(x, 1e5), x.amax(-1), atol=1e-3, rtol=0)


def test_mellowmax_shift_equivariance():
    x = torch.randn(32, 31, dtype=torch.float64)
    for c in (-250.0, 3.5, 1e3):
        torch.testing.assert_close(mellowmax(x + c, 0.05), mellowmax(x, 0.05) + c)


def test_mellowmax_of_equal_values_is_exact():
    x = torch.full((5, 31), 123.456)
    assert torch.equal(mellowmax(x, 0.05), x[:, 0])


def test_mellowmax_small_eta_in_float32_is_accurate():
    # logsumexp(eta x) - log n cancels catastrophically in float32 for small eta.
    x = torch.tensor([1.0, 2.0, 3.0])
    assert abs(mellowmax(x, 1e-6).item() - 2.0) < 1e-4


def test_mellowmax_known_value():
    x = torch.tensor([0.0, math.log(3.0)], dtype=torch.float64)
    # mean(exp(x)) = 2 -> M_1 = log 2.
    torch.testing.assert_close(mellowmax(x, 1.0), torch.tensor(math.log(2.0), dtype=torch.float64))


def test_dim_argument():
    x = torch.randn(4, 7, 5)
    torch.testing.assert_close(mellowmax(x, 0.5, dim=1), mellowmax(x.transpose(1, 2), 0.5))
    torch.testing.assert_close(
        boltzmann_softmax(x, 0.5, dim=1), boltzmann_softmax(x.transpose(1, 2), 0.5)
    )


@pytest.mark.parametrize("op", [mellowmax, boltzmann_softmax])
@pytest.mark.parametrize("eta", [0.0, -1.0, float("inf"), float("nan")])
def test_invalid_eta_raises(op, eta):
    with pytest.raises(ValueError, match="eta"):
        op(torch.randn(3), eta)


def test_mellowmax_gradient_is_softmax_weights():
    x = torch.randn(31, dtype=torch.float64, requires_grad=True)
    mellowmax(x, 0.7).backward()
    expected = torch.softmax(0.7 * x.detach(), -1)
    torch.testing.assert_close(x.grad, expected)
