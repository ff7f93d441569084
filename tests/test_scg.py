"""Scaled conjugate gradient: exactness on quadratics, Rosenbrock, batching, frozen problems."""

import pytest
import torch

from agents.optim import default_sigma0, scg

F64 = torch.float64
RULES = ["nabney", "moller"]


def spd_problem(n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    m = torch.randn(n, n, generator=g, dtype=F64)
    a = m @ m.T + 0.5 * torch.eye(n, dtype=F64)
    b = torch.randn(n, generator=g, dtype=F64)
    return a, b


def rosenbrock(x: torch.Tensor) -> torch.Tensor:
    return (1 - x[..., 0]) ** 2 + 100 * (x[..., 1] - x[..., 0] ** 2) ** 2


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("n", [2, 10, 30])
def test_spd_quadratic_reaches_exact_minimiser_within_3n(rule, n):
    a, b = spd_problem(n, seed=n)
    exact = torch.linalg.solve(a, b)

    def loss(x):
        return 0.5 * x @ a @ x - b @ x

    result = scg(loss, [torch.zeros(n, dtype=F64)], iterations=3 * n, rule=rule)
    error = (result.params[0] - exact).norm() / exact.norm()
    assert error < 1e-6
    assert result.loss == pytest.approx(loss(exact).item(), rel=1e-9)


@pytest.mark.parametrize("rule", RULES)
def test_rosenbrock_converges_within_500_iterations(rule):
    start = torch.tensor([-1.2, 1.0], dtype=F64)
    result = scg(rosenbrock, [start], iterations=500, rule=rule)
    assert result.loss.item() < 1e-6
    assert torch.allclose(result.params[0], torch.ones(2, dtype=F64), atol=1e-3)
    assert start.tolist() == [-1.2, 1.0], "the input must not be modified"


@pytest.mark.parametrize("rule", RULES)
def test_batch_of_different_problems_equals_each_alone(rule):
    # Different quadratics in one batch; each alone is the same expression on a batch of one, so
    # any difference would come from problems leaking into each other.
    n, batch = 6, 5
    problems = [spd_problem(n, seed=s) for s in range(batch)]
    a = torch.stack([p[0] for p in problems])
    b = torch.stack([p[1] for p in problems])
    starts = torch.randn(batch, n, generator=torch.Generator().manual_seed(1), dtype=F64)

    def quadratics(x, a, b):  # x [k, n]
        return 0.5 * (x.unsqueeze(-2) @ a @ x.unsqueeze(-1)).reshape(-1) - (b * x).sum(-1)

    together = scg(lambda x: quadratics(x, a, b), [starts], iterations=12, batch_ndim=1, rule=rule)
    for i in range(batch):
        sl = slice(i, i + 1)
        alone = scg(lambda x, sl=sl: quadratics(x, a[sl], b[sl]), [starts[sl]], iterations=12,
                    batch_ndim=1, rule=rule)
        torch.testing.assert_close(together.params[0][sl], alone.params[0], rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(together.loss[sl], alone.loss, rtol=1e-12, atol=1e-14)
        assert together.iterations[i] == alone.iterations[0]


def test_batch_with_two_batch_dims_and_several_tensors():
    # Rosenbrock split over two parameter tensors, batch (2, 3) of different starts.
    g = torch.Generator().manual_seed(3)
    u = torch.randn(2, 3, generator=g, dtype=F64)
    v = torch.randn(2, 3, generator=g, dtype=F64)

    def loss(u, v):
        return (1 - u) ** 2 + 100 * (v - u**2) ** 2

    together = scg(loss, [u, v], iterations=60, batch_ndim=2)
    for i in range(2):
        for j in range(3):
            alone = scg(loss, [u[i, j], v[i, j]], iterations=60)
            for k in range(2):
                torch.testing.assert_close(together.params[k][i, j], alone.params[k],
                                           rtol=1e-9, atol=1e-9)


def test_zero_gradient_element_is_left_unchanged_without_nan():
    a, b = spd_problem(4, seed=7)
    exact = torch.linalg.solve(a, b)
    starts = torch.stack([exact, torch.zeros(4, dtype=F64), exact + 1.0])
    # Element 0 starts at the minimiser of a quadratic whose gradient vanishes there exactly.
    shifts = torch.stack([torch.zeros(4, dtype=F64), b, b])

    def loss(x):
        # Element 0: 0.5 (x - exact)^T A (x - exact), gradient exactly zero at x = exact.
        d0 = x[0] - exact
        first = 0.5 * d0 @ a @ d0
        rest = 0.5 * torch.einsum("bi,ij,bj->b", x[1:], a, x[1:]) - (shifts[1:] * x[1:]).sum(-1)
        return torch.cat([first.reshape(1), rest])

    result = scg(loss, [starts], iterations=20, batch_ndim=1)
    assert torch.equal(result.params[0][0], exact)
    assert bool(result.converged[0])
    assert result.iterations[0] == 0
    assert torch.isfinite(result.params[0]).all() and torch.isfinite(result.loss).all()
    torch.testing.assert_close(result.params[0][1], exact, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(result.params[0][2], exact, rtol=1e-8, atol=1e-10)


def test_converged_problem_stays_put_while_others_continue():
    # A 1-D quadratic converges in one step; Rosenbrock beside it keeps going.
    x = torch.tensor([[3.0, 0.0], [-1.2, 1.0]], dtype=F64)

    def loss(x):
        quad = (x[0, 0] - 1) ** 2 + (x[0, 1] - 1) ** 2
        return torch.stack([quad, rosenbrock(x[1])])

    result = scg(loss, [x], iterations=200, batch_ndim=1)
    assert bool(result.converged[0])
    assert result.iterations[0] < result.iterations[1]
    assert torch.isfinite(result.params[0]).all()
    torch.testing.assert_close(result.params[0], torch.ones(2, 2, dtype=F64), atol=1e-4, rtol=0)


def test_rules_differ_and_bad_arguments_are_rejected():
    start = torch.tensor([-1.2, 1.0], dtype=F64)
    nab = scg(rosenbrock, [start], iterations=20, rule="nabney")
    mol = scg(rosenbrock, [start], iterations=20, rule="moller")
    assert not torch.equal(nab.params[0], mol.params[0])
    with pytest.raises(ValueError, match="rule"):
        scg(rosenbrock, [start], iterations=5, rule="fletcher")
    with pytest.raises(ValueError, match="batch shape"):
        scg(lambda a, b: a.sum(-1) + b.sum(-1), [torch.zeros(2, 3), torch.zeros(3, 3)],
            iterations=1, batch_ndim=1)


def test_float32_default_step_is_larger():
    assert default_sigma0(torch.float64) == 1e-6
    assert default_sigma0(torch.float32) > 1e-5


def test_zero_iterations_returns_start_and_its_loss():
    start = torch.tensor([0.5, 0.5], dtype=F64)
    result = scg(rosenbrock, [start], iterations=0)
    assert torch.equal(result.params[0], start)
    assert result.loss.item() == pytest.approx(rosenbrock(start).item())


def test_the_scg_optimiser_object_is_scg_with_its_settings():
    from agents.optim import SCG

    g = torch.Generator().manual_seed(3)
    target = torch.randn(4, 6, generator=g, dtype=torch.float64)

    def loss(w):
        return ((w - target) ** 4).sum(-1)

    from agents.optim import autograd_value_and_grad

    start = [torch.zeros(4, 6, dtype=torch.float64)]
    for rule in ("nabney", "moller"):
        direct = scg(loss, start, iterations=7, batch_ndim=1, rule=rule)
        optimiser = SCG(iterations=7, rule=rule, batch_ndim=1)
        result = optimiser(start, autograd_value_and_grad(loss))
        assert torch.equal(result.params[0], direct.params[0])
        assert torch.equal(result.loss, direct.loss)
    with pytest.raises(ValueError, match="rule"):
        SCG(iterations=3, rule="fletcher")
    with pytest.raises(ValueError, match="iterations"):
        SCG(iterations=-1)
