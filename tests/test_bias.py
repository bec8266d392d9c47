"""Eqs. (13), (14), (16) on a 1-D Gaussian policy with a quadratic critic, where all is exact."""

import math

import pytest
import torch
from torch.func import grad, jacrev, vmap

from kshot_paper.bias import (
    QuadraticQ,
    analytic_second_order,
    fisher_information,
    gaussian_log_prob,
    reparam_meta_gradient,
    reparam_second_order,
    score_function_bias_closed_form,
    score_function_meta_gradient,
    score_function_second_order,
    soft_value_closed_form,
    soft_value_gradient_closed_form,
    true_meta_gradient,
)

DT = torch.float64
Q = QuadraticQ(k=1.5, a_star=-0.4, b=0.2)
ALPHA_TEMP = 0.5
LOG_STD = math.log(0.7)
THETAS = {  # θ = (μ, log σ) and θ = (μ,) at a fixed log σ
    "mean_log_std": (torch.tensor([0.3, LOG_STD], dtype=DT), None),
    "mean": (torch.tensor([0.3], dtype=DT), LOG_STD),
}


def normal(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=DT)


def within(estimate, target, std_error, n_se=4.0, floor=1e-9):
    return torch.all((estimate - target).abs() <= n_se * std_error + floor)


@pytest.mark.parametrize("which", THETAS)
def test_analytic_13_equals_autograd_and_finite_difference_hessian(which):
    """Eq. (13), true form: the closed-form Hessian = autograd and central differences of J."""
    theta, log_std = THETAS[which]
    analytic = analytic_second_order(theta, Q, ALPHA_TEMP, log_std)
    auto = torch.autograd.functional.hessian(
        lambda th: soft_value_closed_form(th, Q, ALPHA_TEMP, log_std), theta)
    torch.testing.assert_close(analytic, auto, rtol=1e-12, atol=1e-12)
    h, p = 1e-4, theta.shape[0]
    fd = torch.zeros(p, p, dtype=DT)
    for i in range(p):
        for j in range(p):
            ei, ej = h * torch.eye(p, dtype=DT)[i], h * torch.eye(p, dtype=DT)[j]

            def j_at(x):
                return soft_value_closed_form(x, Q, ALPHA_TEMP, log_std)

            fd[i, j] = (j_at(theta + ei + ej) - j_at(theta + ei - ej) - j_at(theta - ei + ej)
                        + j_at(theta - ei - ej)) / (4 * h * h)
    torch.testing.assert_close(analytic, fd, rtol=1e-6, atol=1e-6)


def test_closed_form_soft_value_and_gradient_match_monte_carlo_and_autograd():
    """Eq. (6) for the 1-D Gaussian: closed-form J = MC mean of Q − α log π; ∇J = autograd."""
    theta, _ = THETAS["mean_log_std"]
    eps = normal(200_000)
    actions = theta[0] + theta[1].exp() * eps
    samples = Q(actions) - ALPHA_TEMP * gaussian_log_prob(theta, actions)
    closed = soft_value_closed_form(theta, Q, ALPHA_TEMP)
    assert within(samples.mean(), closed, samples.std() / math.sqrt(eps.numel()))
    auto = torch.func.grad(lambda th: soft_value_closed_form(th, Q, ALPHA_TEMP))(theta)
    torch.testing.assert_close(soft_value_gradient_closed_form(theta, Q, ALPHA_TEMP), auto)


def test_paper_form_of_13_is_hessian_with_log_pi_frozen():
    """Eq. (13) as printed, E[(∇²log π + ∇log π ∇log πᵀ)(Q − α log π)], = true Hessian + αF."""
    theta, _ = THETAS["mean_log_std"]
    paper = analytic_second_order(theta, Q, ALPHA_TEMP, form="paper")
    true = analytic_second_order(theta, Q, ALPHA_TEMP)
    torch.testing.assert_close(paper, true + ALPHA_TEMP * fisher_information(theta))
    assert (paper - true).abs().max() > 0.5  # the omission matters at this α
    torch.testing.assert_close(analytic_second_order(theta, Q, 0.0, form="paper"),
                               analytic_second_order(theta, Q, 0.0))
    # Monte Carlo of the printed integrand.
    eps = normal(200_000, seed=3)
    actions = theta[0] + theta[1].exp() * eps
    weight = Q(actions) - ALPHA_TEMP * gaussian_log_prob(theta, actions)
    hess = vmap(jacrev(jacrev(gaussian_log_prob)), in_dims=(None, 0))(theta, actions)
    score = vmap(grad(gaussian_log_prob), in_dims=(None, 0))(theta, actions)
    per_sample = (hess + score[:, :, None] * score[:, None, :]) * weight[:, None, None]
    se = per_sample.std(0) / math.sqrt(eps.numel())
    assert within(per_sample.mean(0), paper, se)


@pytest.mark.parametrize("which", THETAS)
def test_reparam_16_is_unbiased_for_13_at_every_n(which):
    """Eq. (16): its mean matches the true (13) within a few standard errors for N = 10..10^5."""
    theta, log_std = THETAS[which]
    true = analytic_second_order(theta, Q, ALPHA_TEMP, log_std)
    errors = []
    for n in (10, 1_000, 100_000):
        est = reparam_second_order(theta, Q, ALPHA_TEMP, normal(n, seed=n), log_std)
        assert est.per_sample.shape == (n, theta.shape[0], theta.shape[0])
        assert within(est.mean, true, est.std_error)
        errors.append(est.std_error.max().item())
    if which == "mean":  # ∇²_μ of the reparameterized value is the constant −2k
        assert max(errors) < 1e-12
    else:  # standard error shrinks like 1/√N
        assert errors[2] < errors[0] / 50


@pytest.mark.parametrize("which", THETAS)
def test_score_function_14_converges_to_a_biased_value(which):
    """Eq. (14): the mean converges to (13) + the closed-form bias, many SEs away from (13)."""
    theta, log_std = THETAS[which]
    true = analytic_second_order(theta, Q, ALPHA_TEMP, log_std)
    gap = score_function_bias_closed_form(theta, Q, ALPHA_TEMP, log_std)
    est = score_function_second_order(theta, Q, ALPHA_TEMP, normal(100_000, seed=11), log_std)
    assert within(est.mean, true + gap, est.std_error)
    assert (est.mean - true)[0, 0].abs() > 20 * est.std_error[0, 0]
    # The gap against the paper's printed (13) is the same estimator, another reference.
    paper_gap = score_function_bias_closed_form(theta, Q, ALPHA_TEMP, log_std, relative_to="paper")
    torch.testing.assert_close(
        paper_gap, gap - ALPHA_TEMP * fisher_information(theta, log_std))


def test_score_function_bias_hand_computed():
    """Eq. (14) − (13) for θ = μ, k = 1, a* = b = α = 0, σ = 1: E[(14)] = −J/σ² = 1, (13) = −2."""
    q = QuadraticQ(k=1.0, a_star=0.0, b=0.0)
    theta = torch.tensor([0.0], dtype=DT)
    assert analytic_second_order(theta, q, 0.0, 0.0).item() == pytest.approx(-2.0)
    assert score_function_bias_closed_form(theta, q, 0.0, 0.0).item() == pytest.approx(3.0)
    # One sample by hand: ∇²_μ log π = −1/σ² and the weight Q(a) = −a², a = ε = 0.5.
    est = score_function_second_order(theta, q, 0.0, torch.tensor([0.5], dtype=DT), 0.0)
    assert est.per_sample.item() == pytest.approx(0.25)


def test_estimators_vectorize_over_repetitions():
    """Eqs. (14), (16): eps [R, N] gives R independent means, equal to R separate calls."""
    theta, _ = THETAS["mean_log_std"]
    eps = normal(4, 50, seed=2)
    for estimator in (score_function_second_order, reparam_second_order):
        batched = estimator(theta, Q, ALPHA_TEMP, eps)
        assert batched.mean.shape == (4, 2, 2) and batched.per_sample.shape == (4, 50, 2, 2)
        for r in range(4):
            single = estimator(theta, Q, ALPHA_TEMP, eps[r])
            torch.testing.assert_close(batched.mean[r], single.mean)
            torch.testing.assert_close(batched.std_error[r], single.std_error)


Q_OUTER = QuadraticQ(k=1.0, a_star=1.0, b=0.0)
INNER_LR = 0.2


@pytest.mark.parametrize("which", THETAS)
def test_true_meta_gradient_equals_autograd_through_the_exact_step(which):
    """Eq. (4): (I + inner_lr ∇²J_in) ∇J_out(θ') = autograd of θ ↦ J_out(θ + lr ∇J_in(θ))."""
    theta, log_std = THETAS[which]

    def j_outer_of_theta(th):
        inner_grad = grad(lambda x: soft_value_closed_form(x, Q, ALPHA_TEMP, log_std))(th)
        return soft_value_closed_form(th + INNER_LR * inner_grad, Q_OUTER, 0.0, log_std)

    expected = grad(j_outer_of_theta)(theta)
    got = true_meta_gradient(theta, Q, Q_OUTER, ALPHA_TEMP, INNER_LR, log_std)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)


def test_reparam_meta_gradient_is_unbiased_and_score_function_is_not():
    """Eq. (4) through an (16)-style step is unbiased for θ = μ; through a (14)-style step not."""
    theta, log_std = THETAS["mean"]
    true = true_meta_gradient(theta, Q, Q_OUTER, ALPHA_TEMP, INNER_LR, log_std)
    eps = normal(4_000, 20, seed=5)  # 4000 repetitions of an N = 20 adaptation batch
    reparam = reparam_meta_gradient(theta, Q, Q_OUTER, ALPHA_TEMP, INNER_LR, eps, log_std)
    score = score_function_meta_gradient(theta, Q, Q_OUTER, ALPHA_TEMP, INNER_LR, eps, log_std)
    assert reparam.shape == score.shape == (4_000, 1)
    se_reparam = reparam.std(0) / math.sqrt(4_000)
    se_score = score.std(0) / math.sqrt(4_000)
    assert within(reparam.mean(0), true, se_reparam)
    assert torch.all((score.mean(0) - true).abs() > 20 * se_score)
    # With no adaptation step both are exactly ∇J_out(θ): the bias is in the step.
    for estimator in (reparam_meta_gradient, score_function_meta_gradient):
        no_step = estimator(theta, Q, Q_OUTER, ALPHA_TEMP, 0.0, eps[:3], log_std)
        expected = soft_value_gradient_closed_form(theta, Q_OUTER, 0.0, log_std)
        torch.testing.assert_close(no_step, expected.expand(3, 1))
