"""The adaptation step U(θ, D) (eqs. (5), (11), (12), (15), (17)) and the meta-objectives (eq. (4)).

All networks here are tiny and float64, so gradients can be compared exactly and checked by
finite differences.
"""

import copy

import pytest
import torch
from helpers import DT, make_data, make_nets
from torch.func import functional_call

from kshot_paper.adaptation import (
    AdaptationStep,
    TrialBuffers,
    adapt,
    adapt_tasks,
    adapt_tasks_reference,
    batched_policy,
    batched_policy_log_prob,
    critic_meta_objective,
    reinforce_meta_objective,
    reparam_adaptation_objective,
    score_adaptation_objective,
)
from kshot_paper.networks import ContextEncoder

ALPHA_TEMP = 0.3
INNER_LR = 0.5


def theta_of(policy):
    return dict(policy.named_parameters())


def stack1(params):
    return {k: v.unsqueeze(0) for k, v in params.items()}


def hand_reparam_step(policy, q_net, obs, ctx, eps, inner_lr):
    """θ + lr ∇_θ mean(Q − α log π) with the modules' own parameters, no functional machinery."""
    action, log_prob, _ = policy(obs, ctx, eps)
    objective = (q_net(obs, action, ctx) - ALPHA_TEMP * log_prob).mean()
    grads = torch.autograd.grad(objective, list(policy.parameters()))
    return {k: p + inner_lr * g for (k, p), g in zip(policy.named_parameters(), grads, strict=True)}


def hand_score_gradient(policy, q_net, obs, ctx, pre_tanh):
    """Eq. (12) by hand: (1/M) Σ_i ∇ log π(a_i) · w_i with w_i = Q − α log π computed as numbers."""
    params = list(policy.parameters())
    total = [torch.zeros_like(p) for p in params]
    for i in range(obs.shape[0]):
        with torch.no_grad():
            action = policy.action_bias + policy.action_scale * torch.tanh(pre_tanh[i])
            weight = (q_net(obs[i], action, ctx[i])
                      - ALPHA_TEMP * policy.log_prob(obs[i], ctx[i], pre_tanh[i])).item()
        score = torch.autograd.grad(policy.log_prob(obs[i], ctx[i], pre_tanh[i]), params)
        total = [acc + weight * s for acc, s in zip(total, score, strict=True)]
    return [acc / obs.shape[0] for acc in total]


# --------------------------------------------------------------------------- reductions


@pytest.mark.parametrize("estimator", ["reparam", "score"])
def test_inner_lr_zero_returns_theta(estimator):
    """Eq. (5)/(17): U(θ, D) with inner_lr = 0 is θ exactly, for every task."""
    policy, q_net = make_nets()
    obs, ctx, eps, pre_tanh = make_data(policy, 3, 4)
    noise = eps if estimator == "reparam" else pre_tanh
    adapted = adapt_tasks(AdaptationStep(policy, q_net, 0.0, ALPHA_TEMP, estimator),
                          TrialBuffers(obs, ctx, noise))
    for name, p in policy.named_parameters():
        assert adapted[name].shape == (3, *p.shape)
        for i in range(3):
            assert torch.equal(adapted[name][i], p)


def test_first_order_equals_detached_adapted_params():
    """Eq. (4) without its second-order term: first_order gives ∇_θ J = ∇_θ' J at θ'."""
    policy, q_net = make_nets()
    obs, ctx, eps, _ = make_data(policy, 1, 6)
    t_obs, t_ctx, t_eps, _ = make_data(policy, 1, 5, seed=2)
    theta = theta_of(policy)

    def inner(p):
        return reparam_adaptation_objective(p, policy, q_net, obs[0], ctx[0], eps[0], ALPHA_TEMP)

    def outer(p):
        return critic_meta_objective(stack1(p), policy, q_net, t_obs, t_ctx, t_eps, ALPHA_TEMP)

    first = adapt(theta, inner, INNER_LR, first_order=True)
    second = adapt(theta, inner, INNER_LR)
    leaves = {k: v.detach().requires_grad_() for k, v in second.items()}
    at_adapted = torch.autograd.grad(outer(leaves), list(leaves.values()))
    fo_meta = torch.autograd.grad(outer(first), list(theta.values()))
    so_meta = torch.autograd.grad(outer(second), list(theta.values()))
    for name, a, f in zip(theta, at_adapted, fo_meta, strict=True):
        torch.testing.assert_close(first[name], second[name], rtol=0, atol=0)
        torch.testing.assert_close(f, a, rtol=1e-12, atol=1e-12)
    # The second-order term is really there (else the two cases would not be told apart).
    assert max((s - f).abs().max().item() for s, f in zip(so_meta, fo_meta, strict=True)) > 1e-4


# --------------------------------------------------------------------------- analytic identities


def test_meta_gradient_of_quadratic_inner_objective():
    """Eq. (4) with the step of Eq. (11): for J_in = ½θᵀAθ + gᵀθ, θ' = θ + inner_lr ∇J_in and
    ∇_θ J_out(θ') = (I + inner_lr·A) ∇J_out(θ')."""
    g = torch.Generator().manual_seed(0)
    params = {"w": torch.randn(3, generator=g, dtype=DT, requires_grad=True),
              "m": torch.randn(2, 2, generator=g, dtype=DT, requires_grad=True)}
    b = torch.randn(7, 7, generator=g, dtype=DT)
    a, lin = b + b.T, torch.randn(7, generator=g, dtype=DT)

    def flat(p):
        return torch.cat([p["w"].reshape(-1), p["m"].reshape(-1)])

    def inner(p):
        x = flat(p)
        return 0.5 * x @ a @ x + lin @ x

    def outer(p):
        x = flat(p)
        return torch.sin(x).sum() + 0.3 * (x**3).sum()

    adapted = adapt(params, inner, 0.1)
    meta = torch.autograd.grad(outer(adapted), list(params.values()))
    x_adapted = flat(adapted).detach().requires_grad_()
    outer_grad = torch.autograd.grad(torch.sin(x_adapted).sum() + 0.3 * (x_adapted**3).sum(),
                                     x_adapted)[0]
    expected = (torch.eye(7, dtype=DT) + 0.1 * a) @ outer_grad
    torch.testing.assert_close(torch.cat([m.reshape(-1) for m in meta]), expected)
    torch.testing.assert_close(flat(adapted), flat(params) + 0.1 * (a @ flat(params) + lin))


def _flat_meta_objective():
    """θ (flat) ↦ J_out(U(θ)): eq. (17) step on a trial buffer, critic objective on test states."""
    policy, q_net = make_nets(obs_dim=2, ctx_dim=1, act_dim=1, hidden=(3,), seed=3)
    obs, ctx, eps, _ = make_data(policy, 1, 4)
    t_obs, t_ctx, t_eps, _ = make_data(policy, 1, 3, seed=2)
    shapes = [(k, p.shape) for k, p in policy.named_parameters()]
    theta0 = torch.cat([p.detach().reshape(-1) for p in policy.parameters()])

    def meta(vec):
        parts = torch.split(vec, [s.numel() for _, s in shapes])
        theta = {k: part.view(s) for (k, s), part in zip(shapes, parts, strict=True)}

        def inner(p):
            return reparam_adaptation_objective(p, policy, q_net, obs[0], ctx[0], eps[0],
                                                ALPHA_TEMP)

        adapted = adapt(theta, inner, INNER_LR)
        return critic_meta_objective(stack1(adapted), policy, q_net, t_obs, t_ctx, t_eps,
                                     ALPHA_TEMP)

    return meta, theta0


def test_meta_gradient_passes_gradcheck():
    """Eq. (4)/(15)/(17): autograd's ∇_θ J_out(U(θ)) through the reparameterized step equals
    finite differences (float64)."""
    meta, theta0 = _flat_meta_objective()
    assert torch.autograd.gradcheck(meta, (theta0.clone().requires_grad_(),))


def test_meta_gradient_passes_gradgradcheck():
    """Eq. (4)/(17): the Hessian of θ ↦ J_out(U(θ)) (third derivatives of J^SAC) is consistent."""
    meta, theta0 = _flat_meta_objective()
    assert torch.autograd.gradgradcheck(meta, (theta0.clone().requires_grad_(),))


def test_reparam_objective_is_the_soft_value_at_the_stored_trial_actions():
    """Eq. (15) on D: with the trial phase's ε_i, μ_θ(ε_i) is the stored action (its pre-tanh
    value), so the objective is the masked mean of Q − α log π at the stored actions."""
    policy, q_net = make_nets()
    obs, ctx, eps, pre_tanh = make_data(policy, 1, 6)
    obs, ctx, eps, pre_tanh = obs[0], ctx[0], eps[0], pre_tanh[0]
    mask = torch.tensor([True, True, False, True, False, True])
    value = reparam_adaptation_objective(theta_of(policy), policy, q_net, obs, ctx, eps,
                                         ALPHA_TEMP, mask)
    with torch.no_grad():
        stored = policy.action_bias + policy.action_scale * torch.tanh(pre_tanh)
        soft = q_net(obs, stored, ctx) - ALPHA_TEMP * policy.log_prob(obs, ctx, pre_tanh)
    torch.testing.assert_close(value, soft[mask].mean())


# --------------------------------------------------------------------------- stop-gradients


def test_score_surrogate_gradient_treats_weight_as_constant():
    """Eq. (12): ∇ of the surrogate = (1/M) Σ ∇log π(a_i) · (Q − α log π)_⊥, weight constant."""
    policy, q_net = make_nets()
    obs, ctx, _, pre_tanh = make_data(policy, 1, 5)
    obs, ctx, pre_tanh = obs[0], ctx[0], pre_tanh[0]
    surrogate = score_adaptation_objective(theta_of(policy), policy, q_net, obs, ctx, pre_tanh,
                                           ALPHA_TEMP)
    got = torch.autograd.grad(surrogate, list(policy.parameters()))
    expected = hand_score_gradient(policy, q_net, obs, ctx, pre_tanh)
    for a, e in zip(got, expected, strict=True):
        torch.testing.assert_close(a, e, rtol=1e-10, atol=1e-12)
    # Without the ⊥ the gradient differs (so the comparison above can fail).
    log_prob = policy.log_prob(obs, ctx, pre_tanh)
    action = policy.action_bias + policy.action_scale * torch.tanh(pre_tanh)
    naive = (log_prob * (q_net(obs, action, ctx) - ALPHA_TEMP * log_prob)).mean()
    naive_grad = torch.autograd.grad(naive, list(policy.parameters()))
    assert max((n - e).abs().max().item() for n, e in zip(naive_grad, expected, strict=True)) > 1e-4


@pytest.mark.parametrize("estimator", ["reparam", "score"])
@pytest.mark.parametrize("outer_estimator", ["critic", "reinforce"])
def test_critic_and_encoder_get_no_gradient_from_meta_objectives(estimator, outer_estimator):
    """Algorithm 1: ∇_θ J^{K-shot} (eqs. (4), (5), (17)) reaches θ only — ψ and φ get none."""
    policy, q_net = make_nets()
    encoder = ContextEncoder(3, 2, context_dim=2, embed_dim=4).to(DT)
    obs, _, eps, pre_tanh = make_data(policy, 2, 4)
    rew, nxt = torch.randn(2, 4, dtype=DT), torch.randn(2, 4, 3, dtype=DT)
    act = policy.action_bias + policy.action_scale * torch.tanh(pre_tanh)
    ctx = encoder.sequence(obs, act, rew, nxt)  # with grad: the step must cut it
    trial_ctx, test_ctx = ctx[:, :-1], ctx[:, 1:]
    noise = eps if estimator == "reparam" else pre_tanh
    adapted = adapt_tasks(AdaptationStep(policy, q_net, INNER_LR, ALPHA_TEMP, estimator),
                          TrialBuffers(obs, trial_ctx, noise))
    if outer_estimator == "critic":
        objective = critic_meta_objective(adapted, policy, q_net, obs, test_ctx, eps, ALPHA_TEMP)
    else:
        returns = torch.randn(2, 4, dtype=DT)
        objective = reinforce_meta_objective(adapted, policy, obs, test_ctx, pre_tanh, returns)
    objective.backward()
    assert all(p.grad is None for p in q_net.parameters())
    assert all(p.grad is None for p in encoder.parameters())
    assert all(p.grad is not None for p in policy.parameters())


# --------------------------------------------------------------------------- batching


@pytest.mark.parametrize("estimator", ["reparam", "score"])
def test_adapt_tasks_equals_separate_adapt_calls(estimator):
    """Eq. (17)/(12): θ'_i of adapt_tasks = one adapt per task = a hand-written gradient step."""
    policy, q_net = make_nets()
    obs, ctx, eps, pre_tanh = make_data(policy, 3, 4)
    noise = eps if estimator == "reparam" else pre_tanh
    inner = reparam_adaptation_objective if estimator == "reparam" else score_adaptation_objective
    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 1, 0]], dtype=torch.bool)
    step = AdaptationStep(policy, q_net, INNER_LR, ALPHA_TEMP, estimator)
    adapted = adapt_tasks(step, TrialBuffers(obs, ctx, noise, mask))
    for i in range(3):
        valid = mask[i]

        def objective(p, i=i, valid=valid):
            return inner(p, policy, q_net, obs[i], ctx[i], noise[i], ALPHA_TEMP, valid)

        separate = adapt(theta_of(policy), objective, INNER_LR)
        if estimator == "reparam":
            by_hand = hand_reparam_step(policy, q_net, obs[i][valid], ctx[i][valid],
                                        eps[i][valid], INNER_LR)
        else:
            grads = hand_score_gradient(policy, q_net, obs[i][valid], ctx[i][valid],
                                        pre_tanh[i][valid])
            by_hand = {k: p + INNER_LR * g
                       for (k, p), g in zip(policy.named_parameters(), grads, strict=True)}
        for name in separate:
            # adapt_tasks takes all steps in one batched pass: equal up to summation order.
            torch.testing.assert_close(adapted[name][i], separate[name], rtol=1e-12, atol=1e-15)
            torch.testing.assert_close(adapted[name][i], by_hand[name], rtol=1e-10, atol=1e-12)
    reference = adapt_tasks_reference(step, TrialBuffers(obs, ctx, noise, mask))
    for name in reference:
        torch.testing.assert_close(adapted[name], reference[name], rtol=1e-12, atol=1e-15)


def test_batched_policy_equals_per_task_functional_call():
    """Test phase: N adapted policies in one vmap call = N functional_call calls."""
    policy, q_net = make_nets()
    obs, ctx, eps, _ = make_data(policy, 3, 4)
    adapted = {k: v.detach() for k, v in
               adapt_tasks(AdaptationStep(policy, q_net, INNER_LR, ALPHA_TEMP),
                           TrialBuffers(obs, ctx, eps)).items()}
    t_obs, t_ctx, t_eps, _ = make_data(policy, 3, 6, seed=5)
    action, log_prob, pre_tanh = batched_policy(policy, adapted, t_obs, t_ctx, t_eps)
    assert action.shape == (3, 6, 2) and log_prob.shape == (3, 6) and pre_tanh.shape == (3, 6, 2)
    for i in range(3):
        params_i = {k: v[i] for k, v in adapted.items()}
        a, lp, u = functional_call(policy, params_i, (t_obs[i], t_ctx[i], t_eps[i]))
        torch.testing.assert_close(action[i], a, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(log_prob[i], lp, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(pre_tanh[i], u, rtol=1e-12, atol=1e-12)
    stored = batched_policy_log_prob(policy, adapted, t_obs, t_ctx, pre_tanh)
    torch.testing.assert_close(stored, log_prob, rtol=1e-10, atol=1e-10)
    # One step per task (no time axis), as the acting loop calls it.
    step = batched_policy(policy, adapted, t_obs[:, 0], t_ctx[:, 0], t_eps[:, 0])
    torch.testing.assert_close(step[0], action[:, 0], rtol=1e-12, atol=1e-12)
    # The tasks really have different parameters.
    assert (adapted["body.0.weight"][0] - adapted["body.0.weight"][1]).abs().max() > 1e-6


def test_critic_meta_objective_is_mean_over_tasks_of_per_task_soft_values():
    """Eq. (5)/(17): J^{K-shot} ≈ (1/N) Σ_i mean over valid t of Q − α log π under θ'_i."""
    policy, q_net = make_nets()
    obs, ctx, eps, _ = make_data(policy, 3, 4)
    adapted = adapt_tasks(AdaptationStep(policy, q_net, INNER_LR, ALPHA_TEMP),
                          TrialBuffers(obs, ctx, eps))
    t_obs, t_ctx, t_eps, _ = make_data(policy, 3, 5, seed=5)
    mask = torch.tensor([[1, 1, 1, 1, 1], [1, 0, 0, 0, 0], [1, 1, 1, 0, 0]], dtype=torch.bool)
    got = critic_meta_objective(adapted, policy, q_net, t_obs, t_ctx, t_eps, ALPHA_TEMP, mask)
    per_task = [reparam_adaptation_objective({k: v[i] for k, v in adapted.items()}, policy, q_net,
                                             t_obs[i][mask[i]], t_ctx[i][mask[i]],
                                             t_eps[i][mask[i]], ALPHA_TEMP)
                for i in range(3)]
    torch.testing.assert_close(got, torch.stack(per_task).mean())


@pytest.mark.parametrize("baseline", ["mean", "none"])
def test_reinforce_meta_objective_gradient_is_score_function_gradient(baseline):
    """Eq. (4)/(2): ∇_θ'_i = (1/N) Σ_t ∇ log π_θ'_i(a_it) (G_it − b_t), b_t the task mean at t."""
    policy, _ = make_nets()
    n, steps = 3, 4
    obs, ctx, _, pre_tanh = make_data(policy, n, steps)
    returns = torch.tensor([[3.0, 2.0, 1.0, 0.5], [1.0, 0.0, -1.0, 9.0], [2.0, 2.0, 4.0, 0.0]],
                           dtype=DT)
    mask = torch.tensor([[1, 1, 1, 1], [1, 1, 1, 0], [1, 1, 0, 0]], dtype=DT)
    g = torch.Generator().manual_seed(7)
    stacked = {k: (v.detach() + 0.1 * torch.randn((n, *v.shape), generator=g, dtype=DT))
               .requires_grad_() for k, v in policy.named_parameters()}
    objective = reinforce_meta_objective(stacked, policy, obs, ctx, pre_tanh, returns,
                                         mask=mask, baseline=baseline)
    got = torch.autograd.grad(objective, list(stacked.values()))
    if baseline == "mean":  # by hand: valid tasks at t = 0, 1: all three; t = 2: 0, 1; t = 3: 0
        b = torch.tensor([2.0, 4.0 / 3.0, 0.0, 0.5], dtype=DT)
    else:
        b = torch.zeros(steps, dtype=DT)
    for i in range(n):
        module = copy.deepcopy(policy)
        with torch.no_grad():
            for k, p in module.named_parameters():
                p.copy_(stacked[k][i])
        expected = [torch.zeros_like(p) for p in module.parameters()]
        for t in range(steps):
            if mask[i, t] == 0:
                continue
            log_prob = module.log_prob(obs[i, t], ctx[i, t], pre_tanh[i, t])
            score = torch.autograd.grad(log_prob, list(module.parameters()))
            advantage = (returns[i, t] - b[t]).item()
            expected = [e + advantage * s / n for e, s in zip(expected, score, strict=True)]
        for gi, e in zip(got, expected, strict=True):
            torch.testing.assert_close(gi[i], e, rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------- errors


def test_adapt_rejects_non_finite_inner_lr():
    """Eq. (5): a NaN or infinite step size raises instead of producing NaN parameters."""
    policy, q_net = make_nets()
    obs, ctx, eps, _ = make_data(policy, 1, 3)
    for bad in (float("nan"), float("inf"), torch.tensor(float("-inf"))):
        with pytest.raises(ValueError, match="inner_lr"):
            adapt_tasks(AdaptationStep(policy, q_net, bad, ALPHA_TEMP), TrialBuffers(obs, ctx, eps))


def test_adapt_rejects_objective_that_ignores_the_params():
    """Eq. (5): an inner objective built on the module's own weights (not the dict) is an error."""
    policy, q_net = make_nets()
    obs, ctx, eps, _ = make_data(policy, 1, 3)
    params = {k: v.detach().clone().requires_grad_() for k, v in policy.named_parameters()}

    def wrong(p):
        action, log_prob, _ = policy(obs[0], ctx[0], eps[0])  # ignores p
        return (q_net(obs[0], action, ctx[0]) - log_prob).mean()

    with pytest.raises(ValueError, match="does not depend on parameters"):
        adapt(params, wrong, INNER_LR)
    with pytest.raises(ValueError, match="scalar"):
        adapt(params, lambda p: p["body.0.weight"], INNER_LR)


def test_mismatched_parameter_names_raise():
    """Eq. (17) and the batched policy: missing or unexpected parameter names raise ValueError."""
    policy, q_net = make_nets()
    obs, ctx, eps, _ = make_data(policy, 2, 3)
    theta = theta_of(policy)
    missing = {k: v for k, v in theta.items() if k != "body.2.bias"}
    with pytest.raises(ValueError, match=r"missing \['body.2.bias'\]"):
        reparam_adaptation_objective(missing, policy, q_net, obs[0], ctx[0], eps[0], ALPHA_TEMP)
    extra = {**{k: v.unsqueeze(0).expand(2, *v.shape) for k, v in theta.items()},
             "typo": torch.zeros(2, 1, dtype=DT)}
    with pytest.raises(ValueError, match=r"unexpected \['typo'\]"):
        batched_policy(policy, extra, obs, ctx, eps)
    unstacked = dict(theta)
    with pytest.raises(ValueError, match="stacked parameter"):
        batched_policy(policy, unstacked, obs, ctx, eps)


@pytest.mark.parametrize("estimator", ["reparam", "score"])
def test_each_estimators_stacked_objective_is_its_reference_per_task(estimator):
    """Eq. (15) and Eq. (12) as training runs them (``[N]`` over stacked θ_i) equal the
    one-task references task by task, where each θ_i differs; the noise each reads is a field
    of the sampler's phases."""
    from dataclasses import fields

    from kshot_paper.adaptation import ESTIMATORS
    from kshot_paper.sampler import Phase

    est = ESTIMATORS[estimator]
    policy, q_net = make_nets()
    obs, ctx, eps, pre_tanh = make_data(policy, n=3, m=4)
    noise = eps if est.noise == "eps" else pre_tanh
    g = torch.Generator().manual_seed(3)
    stacked = {k: v.detach().unsqueeze(0) + 0.1 * torch.randn(3, *v.shape, generator=g,
                                                                dtype=v.dtype)
               for k, v in theta_of(policy).items()}
    mask = torch.tensor([[True] * 4, [True, True, False, True], [True, False, False, False]])
    together = est.objectives(stacked, policy, q_net, obs, ctx, noise, ALPHA_TEMP, mask)
    alone = [est.reference({k: v[i] for k, v in stacked.items()}, policy, q_net, obs[i],
                           ctx[i], noise[i], ALPHA_TEMP, mask[i]) for i in range(3)]
    torch.testing.assert_close(together, torch.stack(alone))
    assert est.noise in {f.name for f in fields(Phase)}
    assert est.equation == {"reparam": "17", "score": "12"}[estimator]
