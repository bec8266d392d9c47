"""The fast paths give the numbers of the plain ones they replace (``kshot_paper.bench``).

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
    AdaptationStep,
    TrialBuffers,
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
from kshot_paper.sampler import EncoderContext, Phase, PhaseSpec, sample_phase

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
        params = adapt_fn(AdaptationStep(policy, q_net, INNER_LR, ALPHA_TEMP, estimator),
                          TrialBuffers(obs, ctx, noise, mask))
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
    data = TrialBuffers(obs, ctx, eps)
    full = adapt_tasks(AdaptationStep(policy, q_net, INNER_LR, ALPHA_TEMP), data)
    first_order = AdaptationStep(policy, q_net, INNER_LR, ALPHA_TEMP, first_order=True)
    first = adapt_tasks(first_order, data)
    ref = adapt_tasks_reference(first_order, data)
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


@pytest.mark.parametrize("device", [None, "cpu"])
@pytest.mark.parametrize("limits", [(None, None, None), (None, 0.3, 1.5), (0.1, 0.2, 0.1)])
def test_sampler_equals_the_plain_loop_it_replaced(limits, device):
    """sample_phase (time-major buffers written in place) = the first plain loop, field by
    field, with tasks that terminate early (frozen, slots invalid) and all of them terminating;
    also with the networks' device given."""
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
            spec = PhaseSpec(episodes, horizon, seeds, noise, keep_infos=True, device=device)
            out = sample_phase(envs, policy, source, state, context, spec)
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
    """All rows full length: ``lengths`` change nothing, bit for bit."""
    torch.manual_seed(0)
    enc = ContextEncoder(2, 1, context_dim=3, embed_dim=4)
    x = [torch.randn(3, 5, 2), torch.randn(3, 5, 1), torch.randn(3, 5), torch.randn(3, 5, 2)]
    with torch.no_grad():
        close(enc.sequence(*x, lengths=torch.full((3,), 5)), enc.sequence(*x), rtol=0, atol=0)


def packed_sequence_reference(enc: ContextEncoder, obs, act, rew, next_obs, lengths):
    """The path :meth:`ContextEncoder.sequence` replaced: rows packed to their lengths
    (``pack_padded_sequence``), so the LSTM never sees the padding."""
    b, t = obs.shape[:2]
    x = torch.relu(enc.embed(enc.transition(obs, act, rew, next_obs)))
    packed = torch.nn.utils.rnn.pack_padded_sequence(x, lengths, batch_first=True,
                                                     enforce_sorted=False)
    out, _ = torch.nn.utils.rnn.pad_packed_sequence(enc.lstm(packed)[0], batch_first=True,
                                                    total_length=t)
    return torch.cat([out.new_zeros(b, 1, enc.context_dim), out], dim=1)


def mixed_length_batch(dtype, b=5, t=40, seed=0):
    """A padded batch whose rows end at different lengths, with large garbage in the padding
    (it must never reach a valid context), and those lengths (no row full: the cut is tested)."""
    g = torch.Generator().manual_seed(seed)
    lengths = torch.tensor([33, 7, 1, 20, 33])[:b]
    x = [torch.randn(b, t, 3, generator=g, dtype=dtype), torch.randn(b, t, 2, generator=g,
                                                                     dtype=dtype),
         torch.randn(b, t, generator=g, dtype=dtype), torch.randn(b, t, 3, generator=g,
                                                                  dtype=dtype)]
    pad = torch.arange(t)[None] >= lengths[:, None]
    x = [torch.where(pad if v.dim() == 2 else pad[..., None], 1e3 * v, v) for v in x]
    return x, lengths


def test_masked_lstm_gives_the_packed_contexts_in_float32():
    """Ant's batches (rows ended by terminations): the unpacked, masked LSTM gives the packed
    path's contexts to 1e-6 in float32, zero past each row's length."""
    torch.manual_seed(0)
    enc = ContextEncoder(3, 2, context_dim=16, embed_dim=8)
    x, lengths = mixed_length_batch(torch.float32)
    with torch.no_grad():
        want = packed_sequence_reference(enc, *x, lengths)
        inputs, inner = [], enc.lstm.forward
        enc.lstm.forward = lambda inp, *a: inputs.append(inp) or inner(inp, *a)
        got = enc.sequence(*x, lengths=lengths)
    # one plain padded tensor, cut to the longest row: never a PackedSequence
    assert [type(i) for i in inputs] == [torch.Tensor] and inputs[0].shape[1] == 33
    assert got.shape == want.shape == (5, 41, 16)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    for row, n in enumerate(lengths.tolist()):
        assert not got[row, n + 1:].any()


def test_masked_lstm_gives_the_packed_contexts_and_gradients_in_float64():
    """Same contexts, and the same gradients for every encoder parameter and every input, of a
    loss that weighs every context slot (padding slots included) differently."""
    torch.manual_seed(0)
    enc = ContextEncoder(3, 2, context_dim=16, embed_dim=8).double()
    x, lengths = mixed_length_batch(torch.float64)
    weights = torch.randn(5, 41, 16, dtype=torch.float64,
                          generator=torch.Generator().manual_seed(4))
    grads = []
    for path in (enc.sequence, lambda *a, lengths: packed_sequence_reference(enc, *a, lengths)):
        inputs = [v.clone().requires_grad_(True) for v in x]
        ctx = path(*inputs, lengths=lengths)
        wrt = [*enc.parameters(), *inputs]
        grads.append((ctx.detach(), torch.autograd.grad((weights * ctx).sum(), wrt)))
    (ctx_a, g_a), (ctx_b, g_b) = grads
    close(ctx_a, ctx_b)
    for a, b in zip(g_a, g_b, strict=True):
        close(a, b)


def test_lstm_turns_cudnn_off_exactly_when_a_gradient_will_be_differentiated_again():
    """cuDNN's LSTM has no double backward: with ``create_graph`` the LSTM runs with cuDNN
    disabled (checked inside the call, on any device), without it under the global setting;
    and on the CPU the contexts can then be differentiated twice (a Hessian-vector product
    against finite differences of the gradient)."""
    from kshot_paper.networks import lstm_backend

    torch.manual_seed(0)
    enc = ContextEncoder(3, 2, context_dim=4, embed_dim=5).double()
    x, lengths = mixed_length_batch(torch.float64, t=12)
    lengths = lengths.clamp(max=12)
    seen = []
    inner = enc.lstm.forward

    def spy(*args, **kwargs):
        seen.append(torch.backends.cudnn.enabled)
        return inner(*args, **kwargs)

    enc.lstm.forward = spy
    default = torch.backends.cudnn.enabled
    enc.sequence(*x, lengths=lengths)
    enc.sequence(*x, lengths=lengths, create_graph=True)
    assert seen == [default, False] and torch.backends.cudnn.enabled == default
    with lstm_backend(True):
        assert not torch.backends.cudnn.enabled
    obs = x[0].clone().requires_grad_(True)

    def grad_of(o, create_graph):
        ctx = enc.sequence(o, *x[1:], lengths=lengths, create_graph=create_graph)
        return torch.autograd.grad((ctx ** 2).sum(), o, create_graph=create_graph)[0]

    g = grad_of(obs, True)
    v = torch.randn_like(obs)
    hvp = torch.autograd.grad((g * v).sum(), obs)[0]
    h = 1e-6
    fd = (grad_of(obs + h * v, False) - grad_of(obs - h * v, False)) / (2 * h)
    torch.testing.assert_close(hvp, fd, rtol=1e-6, atol=1e-7)


def test_fused_adam_takes_the_plain_adam_steps():
    """The trainer's Adam (fused kernel) = torch's plain per-parameter Adam over several steps,
    for matrices, vectors and a 0-d parameter (log α), to 1e-5."""
    from kshot_paper.trainer_state import adam

    g = torch.Generator().manual_seed(0)
    shapes = [(7, 5), (5,), ()]
    start = [torch.randn(s, generator=g) for s in shapes]
    grads = [[torch.randn(s, generator=g) for s in shapes] for _ in range(6)]
    results = []
    for make in (lambda p: adam(p, 3e-2),
                 lambda p: torch.optim.Adam(p, lr=3e-2, foreach=False, fused=False)):
        params = [torch.nn.Parameter(p.clone()) for p in start]
        opt = make(params)
        for step in grads:
            for p, gr in zip(params, step, strict=True):
                p.grad = gr.clone()
            opt.step()
        results.append([p.detach() for p in params])
    assert results[0][0].sub(start[0]).abs().min() > 0  # the steps moved every entry
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert all(group["fused"] for group in adam(
        [torch.nn.Parameter(torch.zeros(2))], 1e-3).param_groups)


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


def test_bench_trainer_rows_have_the_names_and_keys_that_runs_compare_by():
    """The rows of ``make bench`` (smoke-sized here): per benchmark the iteration's parts, whose
    seconds add up to the iteration and whose shares to 1, and the critic step per transition;
    the SAC reference, the critic in its units, and the matmul peak with the critic's fraction."""
    from kshot_paper.bench import ITERATION_PARTS, TARGETS, trainer_rows, verdict

    rows = {r["row"]: r for r in trainer_rows(1, 1, preset="smoke")}
    assert list(rows) == ["iteration/cheetah_dir", "iteration/ant_dir", "critic_update/cheetah_dir",
                          "critic_update/ant_dir", "sac_reference", "critic_vs_sac",
                          "matmul_peak"]
    for bench in ("cheetah_dir", "ant_dir"):
        it = rows[f"iteration/{bench}"]
        assert set(it["seconds"]) == set(it["share"]) == {*ITERATION_PARTS, "other"}
        assert sum(it["seconds"].values()) == pytest.approx(it["iteration_s"])
        assert sum(it["share"].values()) == pytest.approx(1.0)
        assert all(it["seconds"][k] > 0 for k in ITERATION_PARTS)
        cr = rows[f"critic_update/{bench}"]
        assert cr["per_transition_us"] > 0 and cr["matmul_gflop_per_step"] > 0
        assert cr["valid_transitions_per_batch"] <= cr["slots_per_batch"]
        assert rows["critic_vs_sac"][bench]["critic_step_in_sac_updates"] == pytest.approx(
            cr["step_s"] / rows["sac_reference"]["update_s"])
        assert 0 < rows["matmul_peak"][f"critic_fraction/{bench}"]
        assert 0 < rows["matmul_peak"][f"critic_products_share_of_step/{bench}"] < 1
    assert rows["iteration/ant_dir"]["vs_cheetah_dir"] > 0
    for name in ("iteration/ant_dir", "critic_update/ant_dir", "matmul_peak"):
        assert name in TARGETS and verdict(rows[name]).split()[0] in ("met", "NOT")


@pytest.mark.parametrize("preset", ["long", "strong"])
def test_bench_updates_row_times_the_presets_update_loop(preset):
    """``updates/<benchmark>/<preset>``, the long and strong structure at small widths: the
    loop's cost is its critic steps and meta-updates at the measured rates, and the row says
    which batches and schedule it timed."""
    from kshot_paper.bench import summary, updates_row
    from kshot_paper.config import PRESETS

    small = {"horizon": 20, "hidden": (32, 32), "context_dim": 16, "embed_dim": 16,
             "n_eval_tasks": 2, "max_env_steps": None}
    row = updates_row("cheetah_dir", preset, 4, **small)
    want = PRESETS["cheetah_dir"][preset]
    assert row["row"] == f"updates/cheetah_dir/{preset}"
    assert (row["critic_updates"], row["replay_meta_updates"], row["batch_transitions"]) == (
        want["critic_updates"], want["replay_meta_updates"], want.get("batch_transitions", 0))
    assert row["critic_updates_per_s"] == pytest.approx(1e3 / row["critic_step_ms"])
    assert row["update_loop_s"] == pytest.approx(
        (row["critic_updates"] * row["critic_step_ms"]
         + row["replay_meta_updates"] * row["meta_update_ms"]) / 1e3)
    assert row["critic_step_ms"] > 0 and "critic updates/s" in summary(row)


def test_bench_device_check_compares_updates_times_iterations_and_runs_the_smoke_preset():
    """``--device``'s rows, run here CPU against CPU at smoke size: the same state and batch
    give the same losses and gradients (error 0), both iterations are timed, and every smoke
    run completes and resumes from its checkpoint."""
    from kshot_paper.bench import device_rows

    compare, timing, smoke = device_rows("cpu", compare_preset="smoke", time_preset="smoke",
                                         smoke_benchmarks=("nav2d",))
    assert compare["row"] == "device/compare/ant_dir" and compare["max_relative_error"] == 0
    assert any(k.startswith("meta grad") for k in compare["relative_errors"])
    assert any(k.startswith("critic grad encoder") for k in compare["relative_errors"])
    assert {"loss/q", "loss/v", "loss/meta_replay"} <= set(compare["relative_errors"])
    assert timing["cpu_second_s"] > 0 and timing["speedup"] > 0
    assert smoke["nav2d"]["status"] == smoke["nav2d"]["resumed_status"] == "COMPLETED"


def test_the_fixed_cost_fit_recovers_a_line_and_refuses_batches_of_one_size():
    from kshot_paper.critic_cost import fit_fixed_cost

    points = [(n, 5e-3 + 30e-6 * n) for n in (150, 300, 300, 600, 1200)]
    fit = fit_fixed_cost(points)
    assert fit["fixed_ms"] == pytest.approx(5.0) and fit["per_transition_us"] == pytest.approx(30)
    assert fit["residual_ms"] == pytest.approx(0, abs=1e-9)
    with pytest.raises(ValueError, match="every timed batch held 300 transitions"):
        fit_fixed_cost([(300, 0.01), (300, 0.02)])


def test_the_fixed_cost_verdict_is_the_fits_ratio_and_the_fixed_cost_that_meets_the_bound():
    """Ant's per-transition cost over cheetah's at each one's median batch, by hand; and with
    the fixed cost the verdict asks for, the ratio is the bound."""
    from kshot_paper.critic_cost import fixed_cost_verdict

    rows = {"a": {"fixed_ms": 5.0, "per_transition_us": 30.0, "median_transitions_at_preset": 1200},
            "b": {"fixed_ms": 8.0, "per_transition_us": 30.0, "median_transitions_at_preset": 300}}
    v = fixed_cost_verdict(rows, "a", "b")
    per_a = 5000 / 1200 + 30
    assert v["ratio"] == pytest.approx((8000 / 300 + 30) / per_a)
    assert v["ratio_with_first_slope"] == v["ratio"] and v["slope_ratio"] == 1
    rows["b"]["fixed_ms"] = v["fixed_ms_for_bound"]
    assert fixed_cost_verdict(rows, "a", "b")["ratio"] == pytest.approx(1.25)


def test_bench_critic_cost_rows_split_the_step_and_fit_its_fixed_cost():
    """Rows 8 at smoke size: the profiled shares add to 1, the ceiling (only the products and
    the LSTM paid) is above the step's own fraction of the peak, and the fit's batches come
    from the three horizons."""
    from kshot_paper.bench import TARGETS, critic_cost_rows, summary, verdict

    small = {"horizon": 20, "hidden": (32, 32), "context_dim": 16, "embed_dim": 16,
             "n_eval_tasks": 2, "max_env_steps": None}
    rows = {r["row"]: r for r in critic_cost_rows(3, preset="smoke", **small)}
    assert list(rows) == ["critic_kernels/cheetah_dir", "critic_fixed_cost/cheetah_dir",
                          "critic_kernels/ant_dir", "critic_fixed_cost/ant_dir",
                          "critic_fixed_cost/ant_dir_vs_cheetah_dir",
                          "critic_fixed_cost/cheetah_dir/strong",
                          "critic_fixed_cost/ant_dir/strong"]
    for bench in ("cheetah_dir", "ant_dir"):
        fit = rows[f"critic_fixed_cost/{bench}/strong"]
        assert fit["batches"] == [64, 128, 256] and len(fit["points"]) == 18
        at_256 = fit["fixed_ms"] + fit["per_transition_us"] * 256 / 1e3  # the fit, at the batch
        assert fit["fixed_share_at_preset"] == pytest.approx(fit["fixed_ms"] / at_256)
        assert "transition step" in summary(fit)
    for bench in ("cheetah_dir", "ant_dir"):
        k = rows[f"critic_kernels/{bench}"]
        assert sum(k["share"].values()) == pytest.approx(1.0)
        assert 0 < k["share"]["products"] < 1 and 0 < k["share"]["lstm"] < 1
        assert k["ceiling"] > k["step_fraction_of_peak"] > 0
        assert all(s["fraction_of_peak"] > 0 for s in k["slowest_shapes"])
        fit = rows[f"critic_fixed_cost/{bench}"]
        assert fit["horizons"] == [20, 10, 5] and len(fit["points"]) == 9
        assert summary(fit) and summary(k).startswith("products")
    v = rows["critic_fixed_cost/ant_dir_vs_cheetah_dir"]
    assert v["row"] in TARGETS and verdict(v).split()[0] in ("met", "NOT")
