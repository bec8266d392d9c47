"""Eqs. (6)-(10) on hand-computed numbers, their stop-gradients, and the KL form of eq. (6)."""

import pytest
import torch

from kshot_paper.networks import ContextEncoder, QNetwork, SquashedGaussianPolicy, ValueNetwork
from kshot_paper.objectives import (
    bellman_target,
    masked_mean,
    q_loss,
    soft_value_kl_form,
    soft_value_objective,
    soft_value_target,
    value_loss,
)


def t(*values):
    return torch.tensor(values, dtype=torch.float64)


def test_soft_value_objective_hand_computed():
    """Eq. (6): mean of Q − α log π = mean(1.2, 2.0, 2.9); masked: mean(1.2, 2.9)."""
    q, logp = t(1.0, 2.0, 3.0), t(-1.0, 0.0, 0.5)
    assert soft_value_objective(q, logp, 0.2).item() == pytest.approx(6.1 / 3)
    mask = torch.tensor([True, False, True])
    assert soft_value_objective(q, logp, 0.2, mask=mask).item() == pytest.approx(2.05)


def test_bellman_target_hand_computed():
    """Eq. (7): r + γ·not_done·V' = (1 + 0.5·2, −1 + 0) — no bootstrap past a terminal state."""
    target = bellman_target(t(1.0, -1.0), t(2.0, 4.0), 0.5, t(1.0, 0.0))
    torch.testing.assert_close(target, t(2.0, -1.0))


def test_soft_value_target_hand_computed():
    """Eq. (8): Q − α log π elementwise: (1 + 0.5, 2 − 0.5)."""
    torch.testing.assert_close(soft_value_target(t(1.0, 2.0), t(-1.0, 1.0), 0.5), t(1.5, 1.5))


def test_q_loss_hand_computed_value_and_gradient():
    """Eq. (9): targets (2, −1); errors (−0.5, 1) → L^Q = 0.625, ∂L/∂Q = 2·err/2; masked 0.25."""
    q_pred = t(1.5, 0.0).requires_grad_()
    loss = q_loss(q_pred, t(1.0, -1.0), t(2.0, 4.0), 0.5, t(1.0, 0.0))
    assert loss.item() == pytest.approx(0.625)
    loss.backward()
    torch.testing.assert_close(q_pred.grad, t(-0.5, 1.0))
    masked = q_loss(q_pred, t(1.0, -1.0), t(2.0, 4.0), 0.5, t(1.0, 0.0), mask=t(1.0, 0.0))
    assert masked.item() == pytest.approx(0.25)


def test_value_loss_hand_computed():
    """Eq. (10): targets Q − α log π = (1.5, 1.5); V = (0, 1) → L^V = (2.25 + 0.25)/2."""
    loss = value_loss(t(0.0, 1.0), t(1.0, 2.0), t(-1.0, 1.0), 0.5)
    assert loss.item() == pytest.approx(1.25)
    masked = value_loss(t(0.0, 1.0), t(1.0, 2.0), t(-1.0, 1.0), 0.5, mask=t(0.0, 1.0))
    assert masked.item() == pytest.approx(0.25)


def test_q_loss_gives_target_value_network_no_gradient():
    """Eq. (9): V̂ is a target: no gradient reaches η'; the encoder learns through Q only."""
    torch.manual_seed(0)
    obs_dim, act_dim, ctx_dim, b, steps = 3, 2, 4, 2, 5
    encoder = ContextEncoder(obs_dim, act_dim, context_dim=ctx_dim, embed_dim=6)
    q_net = QNetwork(obs_dim, act_dim, ctx_dim, hidden=(8,))
    v_target = ValueNetwork(obs_dim, ctx_dim, hidden=(8,))
    obs, act = torch.randn(b, steps, obs_dim), torch.randn(b, steps, act_dim)
    rew, nxt = torch.randn(b, steps), torch.randn(b, steps, obs_dim)
    not_done = torch.ones(b, steps)

    def encoder_grads(detach_next_context):
        encoder.zero_grad(set_to_none=True)
        q_net.zero_grad(set_to_none=True)
        ctx = encoder.sequence(obs, act, rew, nxt)
        c_next = ctx[:, 1:].detach() if detach_next_context else ctx[:, 1:]
        v_next = v_target(nxt, c_next)  # built with grad enabled on purpose
        q_loss(q_net(obs, act, ctx[:, :-1]), rew, v_next, 0.99, not_done).backward()
        return [p.grad.clone() for p in encoder.parameters()]

    through_loss = encoder_grads(detach_next_context=False)
    assert all(p.grad is None for p in v_target.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in q_net.parameters())
    through_q_only = encoder_grads(detach_next_context=True)
    for a, c in zip(through_loss, through_q_only, strict=True):
        assert torch.equal(a, c)


def test_value_loss_gives_policy_and_critic_no_gradient():
    """Eq. (10): the target Q − α log π is detached; only V_η receives gradient."""
    torch.manual_seed(0)
    policy = SquashedGaussianPolicy(3, 4, 2, [-1, -1], [1, 1], hidden=(8,))
    q_net, v_net = QNetwork(3, 2, 4, hidden=(8,)), ValueNetwork(3, 4, hidden=(8,))
    obs, ctx = torch.randn(6, 3), torch.randn(6, 4)
    action, log_prob, _ = policy(obs, ctx, torch.randn(6, 2))
    value_loss(v_net(obs, ctx), q_net(obs, action, ctx), log_prob, 0.2).backward()
    assert all(p.grad is None for p in policy.parameters())
    assert all(p.grad is None for p in q_net.parameters())
    assert all(p.grad is not None for p in v_net.parameters())


def test_soft_value_kl_form_identity():
    """Eq. (6): E_π[Q − α log π] = α log Z − α KL(π ‖ softmax(Q/α)) = −α Σ π log(π / e^{Q/α})."""
    g = torch.Generator().manual_seed(0)
    alpha = 0.7
    log_pi = torch.log_softmax(torch.randn(4, 5, generator=g, dtype=torch.float64), -1)
    q = 3 * torch.randn(4, 5, generator=g, dtype=torch.float64)
    direct = (log_pi.exp() * (q - alpha * log_pi)).sum(-1).mean()
    unnormalised_kl = (log_pi.exp() * (log_pi - q / alpha)).sum(-1)
    torch.testing.assert_close(soft_value_kl_form(log_pi, q, alpha), direct)
    torch.testing.assert_close(-alpha * unnormalised_kl.mean(), direct)
    # The Boltzmann policy attains the maximum α log Z, a θ-independent term.
    boltzmann = torch.log_softmax(q / alpha, -1)
    log_z = torch.logsumexp(q / alpha, -1)
    torch.testing.assert_close(soft_value_kl_form(boltzmann, q, alpha), (alpha * log_z).mean())
    assert soft_value_kl_form(log_pi, q, alpha) < (alpha * log_z).mean()


def test_losses_refuse_silent_broadcasting():
    """Eqs. (9), (10): a [B] prediction against a [B, 1] target raises (no [B, B] loss)."""
    with pytest.raises(ValueError, match="shapes"):
        q_loss(torch.zeros(4), torch.zeros(4, 1), torch.zeros(4, 1), 0.9, torch.ones(4, 1))
    with pytest.raises(ValueError, match="shapes"):
        value_loss(torch.zeros(4), torch.zeros(4, 1), torch.zeros(4, 1), 0.2)


def test_masked_mean_of_empty_mask_is_zero():
    """Eqs. (9), (10) masked: an all-invalid batch contributes 0 (not NaN)."""
    assert masked_mean(t(1.0, 2.0), t(0.0, 0.0)).item() == 0.0
    with pytest.raises(ValueError, match="mask shape"):
        masked_mean(t(1.0, 2.0), t(1.0))
