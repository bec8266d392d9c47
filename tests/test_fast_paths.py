"""The fast paths give the numbers of the plain ones they replace (issue 7, ``kshot_paper.bench``).

Each fast path is checked against a plain reference kept for the purpose: the batched adaptation
step against the per-task loop :func:`adapt_tasks_reference` (values θ' and meta-gradients), the
batched-matmul policy against ``vmap(functional_call)``, the ReLU with a constant-mask backward
against ``torch.relu`` up to second derivatives, and the lockstep sampler against the plain
loop it replaced. Networks are tiny and float64 so that the comparisons can be tight.
"""

import numpy as np
import pytest
import torch
from helpers import DT, LineEnv, make_data, make_nets
from torch.func import functional_call, vmap

from kshot_paper import adaptation
from kshot_paper.adaptation import (
    adapt_tasks,
    adapt_tasks_reference,
    batched_policy,
    batched_policy_log_prob,
    critic_meta_objective,
    reinforce_meta_objective,
)
from kshot_paper.networks import (
    ContextEncoder,
    ReLU,
    SquashedGaussianPolicy,
    _ReLUConstantMask,
    mlp,
)
from kshot_paper.sampler import EncoderContext, Phase, run_phase

ALPHA_TEMP, INNER_LR = 0.3, 0.5


def close(a, b, rtol=1e-11, atol=1e-13):
    torch.testing.assert_close(a, b, rtol=rtol, atol=atol)


# --------------------------------------------------------------------------- adaptation


@pytest.mark.parametrize("rows_per_pass", [10_000, 14])  # one pass; groups of 2, 2, 1 tasks
@pytest.mark.parametrize("estimator", ["reparam", "score"])
@pytest.mark.parametrize("outer", ["critic", "reinforce"])
def test_batched_adaptation_gives_the_reference_values_and_meta_gradients(
        rows_per_pass, estimator, outer, monkeypatch):
    """Eq. (17)/(12) and eq. (4): θ'_i and ∇_θ J_out(θ'(θ)) of the batched step equal the loop's,
    with a mask (one task fully masked) and whether the tasks go in one pass or in groups."""
    monkeypatch.setattr(adaptation, "ROWS_PER_PASS", rows_per_pass)
    policy, q_net = make_nets(hidden=(6, 5))
    n, m = 5, 7
    obs, ctx, eps, pre_tanh = make_data(policy, n, m)
    noise = eps if estimator == "reparam" else pre_tanh
    mask = torch.rand(n, m, generator=torch.Generator().manual_seed(3)) > 0.3
    mask[2] = False
    t_obs, t_ctx, t_eps, t_pre = make_data(policy, n, 4, seed=2)
    returns = torch.randn(n, 4, dtype=DT)

    def meta_gradient(adapt_fn):
        policy.zero_grad(set_to_none=True)
        params = adapt_fn(policy, q_net, obs, ctx, noise, INNER_LR, ALPHA_TEMP,
                          estimator=estimator, mask=mask)
        if outer == "critic":
            j = critic_meta_objective(params, policy, q_net, t_obs, t_ctx, t_eps, ALPHA_TEMP)
        else:
            j = reinforce_meta_objective(params, policy, t_obs, t_ctx, t_pre, returns)
        j.backward()
        return params, j, [p.grad.clone() for p in policy.parameters()]

    fast, j_fast, g_fast = meta_gradient(adapt_tasks)
    ref, j_ref, g_ref = meta_gradient(adapt_tasks_reference)
    for name in ref:
        close(fast[name], ref[name])
    close(j_fast, j_ref)
    for a, b in zip(g_fast, g_ref, strict=True):
        close(a, b)
    # The fully masked task is not moved; the others are.
    for name, p in policy.named_parameters():
        close(fast[name][2], p)
    assert (fast["body.0.weight"][0] - policy.body[0].weight).abs().max() > 1e-6


def test_batched_first_order_step_has_the_identity_jacobian():
    """first_order=True: same θ' as the full step, and the meta-gradient is ∇_θ' J_out."""
    policy, q_net = make_nets(hidden=(6, 5))
    obs, ctx, eps, _ = make_data(policy, 3, 6)
    t_obs, t_ctx, t_eps, _ = make_data(policy, 3, 4, seed=2)
    full = adapt_tasks(policy, q_net, obs, ctx, eps, INNER_LR, ALPHA_TEMP)
    first = adapt_tasks(policy, q_net, obs, ctx, eps, INNER_LR, ALPHA_TEMP, first_order=True)
    ref = adapt_tasks_reference(policy, q_net, obs, ctx, eps, INNER_LR, ALPHA_TEMP,
                                first_order=True)
    grads = torch.autograd.grad(
        critic_meta_objective(first, policy, q_net, t_obs, t_ctx, t_eps, ALPHA_TEMP),
        list(policy.parameters()))
    ref_grads = torch.autograd.grad(
        critic_meta_objective(ref, policy, q_net, t_obs, t_ctx, t_eps, ALPHA_TEMP),
        list(policy.parameters()))
    for name in full:
        close(first[name], full[name])
    for a, b in zip(grads, ref_grads, strict=True):
        close(a, b)


class _PolicyOfAnotherType(SquashedGaussianPolicy):
    """Same network; not our exact class, so batched_policy takes its generic vmap path."""


def test_batched_matmul_policy_equals_vmap_over_functional_call():
    """The test phase's N policies θ'_i: batched matmuls = vmap(functional_call), values and
    gradients with respect to the stacked parameters."""
    policy, _ = make_nets(hidden=(6, 5))
    generic = _PolicyOfAnotherType(policy.obs_dim, policy.context_dim, policy.act_dim,
                                   [-1.0] * 2, [2.0] * 2, (6, 5)).to(DT)
    generic.load_state_dict(policy.state_dict())
    n = 4
    obs, ctx, eps, pre_tanh = make_data(policy, n, 5)
    g = torch.Generator().manual_seed(9)
    stacked = {k: (v.detach() + 0.1 * torch.randn((n, *v.shape), generator=g, dtype=DT))
               .requires_grad_() for k, v in policy.named_parameters()}
    for obs_, ctx_, eps_, pre_ in ((obs, ctx, eps, pre_tanh),
                                   (obs[:, 0], ctx[:, 0], eps[:, 0], pre_tanh[:, 0])):
        fast = batched_policy(policy, stacked, obs_, ctx_, eps_)
        slow = batched_policy(generic, stacked, obs_, ctx_, eps_)
        for a, b in zip(fast, slow, strict=True):
            close(a, b)
        fast_lp = batched_policy_log_prob(policy, stacked, obs_, ctx_, pre_)
        slow_lp = batched_policy_log_prob(generic, stacked, obs_, ctx_, pre_)
        close(fast_lp, slow_lp)
        total_fast = fast[0].sum() + fast[1].sum() + fast_lp.sum()
        total_slow = slow[0].sum() + slow[1].sum() + slow_lp.sum()
        for a, b in zip(torch.autograd.grad(total_fast, list(stacked.values())),
                        torch.autograd.grad(total_slow, list(stacked.values())), strict=True):
            close(a, b)
    # And the same as one functional_call per task.
    for i in range(n):
        one = functional_call(policy, {k: v[i] for k, v in stacked.items()},
                              (obs[i], ctx[i], eps[i]))
        close(batched_policy(policy, stacked, obs, ctx, eps)[1][i], one[1])


# --------------------------------------------------------------------------- the ReLU


def test_relu_with_constant_mask_backward_has_relu_values_and_derivatives():
    """Same values, gradients and Hessian-vector products as torch.relu, for an MLP."""
    torch.manual_seed(0)
    ours = mlp(4, (7, 6), 3).to(DT)
    plain = torch.nn.Sequential(*[torch.nn.ReLU() if isinstance(m, ReLU) else m for m in ours])
    assert any(isinstance(m, ReLU) for m in ours)
    x = torch.randn(9, 4, dtype=DT)
    v = [torch.randn_like(p) for p in ours.parameters()]

    def grad_and_hvp(net):
        params = list(net.parameters())
        y = (net(x) ** 3).sum()  # curvature from the loss and through the layers
        grads = torch.autograd.grad(y, params, create_graph=True)
        dot = sum((g * u).sum() for g, u in zip(grads, v, strict=True))
        return y, grads, torch.autograd.grad(dot, params)

    y1, g1, h1 = grad_and_hvp(ours)
    y2, g2, h2 = grad_and_hvp(plain)
    close(y1, y2, rtol=0, atol=0)
    for a, b in zip((*g1, *h1), (*g2, *h2), strict=True):
        close(a, b)
    z = torch.randn(5, 3, dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(_ReLUConstantMask.apply, (z,))
    assert torch.autograd.gradgradcheck(_ReLUConstantMask.apply, (z,))


def test_relu_with_constant_mask_works_under_vmap():
    """vmap(functional_call) over a network with it (the generic batched path) still runs."""
    torch.manual_seed(0)
    net = mlp(3, (4,), 2).to(DT)
    stacked = {k: v.detach().unsqueeze(0).repeat(3, *([1] * v.dim())).requires_grad_()
               for k, v in net.named_parameters()}
    x = torch.randn(3, 5, 3, dtype=DT)
    out = vmap(lambda p, xi: functional_call(net, p, (xi,)))(stacked, x)
    close(out, torch.stack([net(xi) for xi in x]))
    out.sum().backward()
    assert all(p.grad is not None for p in stacked.values())


# --------------------------------------------------------------------------- the sampler


def reference_run_phase(envs, act, contexts, state, context, episodes, horizon, reset_seeds,
                        noise):
    """The sampler as first written: task-major numpy buffers, a fresh copy per step."""
    n, t_total = len(envs), episodes * horizon
    obs_dim, act_dim = envs[0].observation_space.shape[0], envs[0].action_space.shape[0]
    buf = {"obs": np.zeros((n, t_total, obs_dim), np.float32),
           "act": np.zeros((n, t_total, act_dim), np.float32),
           "rew": np.zeros((n, t_total), np.float32),
           "next_obs": np.zeros((n, t_total, obs_dim), np.float32),
           "valid": np.zeros((n, t_total), bool), "terminated": np.zeros((n, t_total), bool)}
    eps_buf, pre_buf = torch.zeros(n, t_total, act_dim), torch.zeros(n, t_total, act_dim)
    ctx_buf = torch.zeros(n, t_total, context.shape[-1])
    infos = [[] for _ in range(n)]
    for e in range(episodes):
        obs = np.empty((n, obs_dim), np.float32)
        for i, env in enumerate(envs):
            obs[i], _ = env.reset(seed=int(reset_seeds[e, i]))
        active = np.ones(n, bool)
        for t in range(horizon):
            j = e * horizon + t
            obs_t, eps = torch.from_numpy(obs), noise(n)
            with torch.no_grad():
                action, _, pre_tanh = act(obs_t, context, eps)
            action_np = action.numpy()
            next_obs, rew = obs.copy(), np.zeros(n, np.float32)
            for i in np.flatnonzero(active):
                o2, r, term, _, info = envs[i].step(action_np[i])
                next_obs[i], rew[i] = o2, r
                buf["terminated"][i, j] = term
                infos[i].append(info)
            buf["obs"][:, j], buf["act"][:, j], buf["rew"][:, j] = obs, action_np, rew
            buf["next_obs"][:, j], buf["valid"][:, j] = next_obs, active
            eps_buf[:, j], pre_buf[:, j], ctx_buf[:, j] = eps, pre_tanh, context
            context, state = contexts.update(state, obs_t, action, torch.from_numpy(rew),
                                             torch.from_numpy(next_obs), torch.from_numpy(active))
            active &= ~buf["terminated"][:, j]
            obs = next_obs
            if not active.any():
                break
    arrays = {k: torch.from_numpy(v) for k, v in buf.items()}
    return Phase(eps=eps_buf, pre_tanh=pre_buf, context=ctx_buf, episodes=episodes,
                 horizon=horizon, infos=infos, **arrays), state, context


@pytest.mark.parametrize("limits", [(None, None, None), (None, 0.3, 1.5), (0.1, 0.2, 0.1)])
def test_sampler_equals_the_plain_loop_it_replaced(limits):
    """run_phase (time-major buffers written in place) = the first plain loop, field by field,
    with tasks that terminate early (frozen, slots invalid) and all of them terminating."""
    torch.manual_seed(0)
    encoder = ContextEncoder(2, 1, context_dim=4, embed_dim=5)
    policy = SquashedGaussianPolicy(2, 4, 1, [-1.0], [1.0], hidden=(8,))
    episodes, horizon = 2, 6
    seeds = np.arange(episodes * len(limits)).reshape(episodes, len(limits))
    results = []
    for sampler in ("fast", "reference"):
        envs = [LineEnv(limit) for limit in limits]
        g = torch.Generator().manual_seed(1)

        def noise(k, g=g):
            return torch.randn(k, 1, generator=g)

        source = EncoderContext(encoder)
        context, state = source.initial(len(envs))
        if sampler == "fast":
            out = run_phase(envs, policy, source, state, context, episodes, horizon, seeds,
                            None, noise, keep_infos=True)
        else:
            out = reference_run_phase(envs, policy, source, state, context, episodes, horizon,
                                      seeds, noise)
        results.append(out)
    (fast, f_state, f_ctx), (ref, r_state, r_ctx) = results
    for name in ("obs", "act", "rew", "next_obs", "eps", "pre_tanh", "context", "valid",
                 "terminated"):
        got, want = getattr(fast, name), getattr(ref, name)
        assert got.shape == want.shape and got.dtype == want.dtype, name
        assert torch.equal(got, want), name
    assert fast.infos == ref.infos
    assert torch.equal(f_ctx, r_ctx)
    assert all(torch.equal(a, b) for a, b in zip(f_state, r_state, strict=True))
    if limits[1] is not None:
        assert not fast.valid.all()


def test_encoder_sequence_without_padding_equals_the_unpacked_path():
    """All rows full length: the packed path is skipped, with the same contexts."""
    torch.manual_seed(0)
    enc = ContextEncoder(2, 1, context_dim=3, embed_dim=4)
    x = [torch.randn(3, 5, 2), torch.randn(3, 5, 1), torch.randn(3, 5), torch.randn(3, 5, 2)]
    with torch.no_grad():
        close(enc.sequence(*x, lengths=torch.full((3,), 5)), enc.sequence(*x), rtol=0, atol=0)


# --------------------------------------------------------------------------- the benchmark


def test_bench_sampling_row_divides_the_sampler_rate_by_the_bare_rate():
    """``python -m kshot_paper.bench``'s sampling row: ratio = sampler steps/s ÷ bare steps/s,
    with a per-step breakdown whose parts are non-negative (a small nav2d case)."""
    from kshot_paper.bench import TARGETS, sampling_row, verdict

    row = sampling_row("nav2d", repeats=1, n_tasks=2)
    assert row["ratio"] == pytest.approx(row["sampler_steps_per_s"] / row["bare_steps_per_s"])
    assert row["trials"] == 3 and row["horizon"] == 100
    parts = row["lockstep_step_us"]
    assert all(parts[k] > 0 for k in ("env", "policy", "encoder"))
    assert parts["env_steps_per_lockstep_step"] == 2
    assert "sampling/cheetah_vel" in TARGETS and verdict(row) == ""
