"""The adaptation step θ' = U(θ, D) and the K-shot meta-objective, eqs. (4), (5), (11)-(17).

Parameters are plain dicts ``{name: tensor}`` as in ``dict(policy.named_parameters())``; networks
are evaluated with :func:`torch.func.functional_call`, so θ' is a new dict whose entries are
differentiable functions of θ and the meta-gradient reaches ``policy.parameters()`` by an
ordinary ``backward()`` (eq. (4): ∇_θ J = ∇_θ' J · ∇_θ θ', ∇_θ θ' = I + inner_lr ∇²_θ J^SAC).

Who trains what (Algorithm 1): the adaptation and meta objectives train θ only. The critic Q_ψ
enters them with detached parameters and the contexts enter detached, so ψ and the encoder φ get
no gradient from here (they are trained by L^Q, eq. (9)).

Two step sizes: ``inner_lr`` is the paper's α in (5)/(11)/(17); ``alpha_temp`` is the paper's α
inside J^SAC (the entropy temperature).

Shapes: one task's trial buffer is ``[M, ·]`` (M = K·H trial states); N tasks at once are
``[N, M, ·]``; test-phase trajectories of N adapted policies are ``[N, T, ·]``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
from torch import nn
from torch.func import functional_call, vmap

from kshot_paper.networks import (
    SquashedGaussianPolicy,
    is_plain_mlp,
    squashed_gaussian,
    squashed_gaussian_log_prob,
    stacked_mlp,
)
from kshot_paper.objectives import masked_mean, soft_value_objective, soft_value_target

Params = dict[str, torch.Tensor]


# --------------------------------------------------------------------------- helpers


def _check_param_names(module: nn.Module, params: Mapping[str, torch.Tensor], what: str) -> None:
    """Raise unless ``params`` names exactly the parameters of ``module``."""
    expected = {name for name, _ in module.named_parameters()}
    got = set(params)
    if got != expected:
        raise ValueError(
            f"{what}: parameter names do not match {type(module).__name__}: "
            f"missing {sorted(expected - got)}, unexpected {sorted(got - expected)}"
        )


def _check_inner_lr(inner_lr) -> None:
    value = float(inner_lr)  # a 0-d tensor is accepted too
    if not math.isfinite(value):
        raise ValueError(f"inner_lr must be finite, got {inner_lr!r}")


def detached_params(module: nn.Module) -> Params:
    """``{name: p.detach()}``: evaluate ``module`` by value, with no gradient to its parameters."""
    return {name: p.detach() for name, p in module.named_parameters()}


class _LogProbCall(nn.Module):
    """Routes ``functional_call`` to :meth:`SquashedGaussianPolicy.log_prob` (not ``forward``)."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, obs, context, pre_tanh):
        return self.policy.log_prob(obs, context, pre_tanh)


def policy_log_prob(policy, params: Params, obs, context, pre_tanh) -> torch.Tensor:
    """log π_θ(a|s, c) under the parameters ``params`` of a stored action given by its pre-tanh
    value. Shapes ``[..., ·]`` → ``[...]``."""
    prefixed = {f"policy.{name}": p for name, p in params.items()}
    return functional_call(_LogProbCall(policy), prefixed, (obs, context, pre_tanh))


def _critic_values(q_net: nn.Module, obs, action, context) -> torch.Tensor:
    """Q(s, a|c) with ψ detached: the action (hence θ) keeps its gradient path, ψ gets none."""
    return functional_call(q_net, detached_params(q_net), (obs, action, context))


# --------------------------------------------------------------------------- inner objectives


def reparam_adaptation_objective(
    params: Params,
    policy: nn.Module,
    q_net: nn.Module,
    obs: torch.Tensor,
    context: torch.Tensor,
    eps: torch.Tensor,
    alpha_temp: float,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The per-task reference of eq. (15) on D: (1/|D|) Σ_i [Q(s_i, a_i|c_i) − α log π_θ(a_i|s_i,
    c_i)], a_i = μ_θ(ε_i); training runs :func:`reparam_adaptation_objectives`, tested against it.

    The reparameterized soft value (eq. (6) of a = μ_θ(ε; s|c)) of π_θ on one task's trial
    buffer D, reusing the stored noise ε_i of the trial phase (so a_i = μ_θ(ε_i; s_i|c_i) is the
    stored action at the current θ): the sum inside eq. (17). Its gradient is the inner gradient
    of eq. (17); its Hessian the unbiased eq. (16).

    Q is evaluated with ψ detached and ``context`` detached, so only θ receives gradient.

    Args:
        params: θ, names as in ``policy.named_parameters()``.
        policy: the :class:`~kshot_paper.networks.SquashedGaussianPolicy` (structure only).
        q_net: Q_ψ(s, a|c).
        obs: s_i, ``[M, obs_dim]``.
        context: c_i, ``[M, context_dim]``.
        eps: ε_i ∼ N(0, I), ``[M, act_dim]``.
        alpha_temp: entropy temperature α.
        mask: optional ``[M]`` of valid trial states.

    Returns:
        A scalar to maximise.
    """
    _check_param_names(policy, params, "reparam_adaptation_objective")
    context = context.detach()
    action, log_prob, _ = functional_call(policy, params, (obs, context, eps))
    q = _critic_values(q_net, obs, action, context)
    return soft_value_objective(q, log_prob, alpha_temp, mask)


def score_adaptation_objective(
    params: Params,
    policy: nn.Module,
    q_net: nn.Module,
    obs: torch.Tensor,
    context: torch.Tensor,
    pre_tanh: torch.Tensor,
    alpha_temp: float,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The per-task reference of eq. (12): surrogate (1/N) Σ_i log π_θ(a_i|s_i, c_i) ·
    (Q(s_i, a_i|c_i) − α log π_θ)_⊥; training runs :func:`score_adaptation_objectives`.

    Its gradient is the score-function (VPG) estimate (12) of ∇_θ J^SAC for the stored actions
    a_i (given by their pre-tanh values, treated as fixed samples). The ⊥ is the explicit
    ``.detach()`` of the weight. Its *value* is not J^SAC; only its gradient is meaningful.
    Differentiating an adaptation step built on it a second time gives eq. (14), which misses the
    ∇log π ∇log π^T and entropy terms of the true Hessian (see :mod:`kshot_paper.bias`).

    Args:
        params: θ, names as in ``policy.named_parameters()``.
        policy: the squashed-Gaussian policy (structure only).
        q_net: Q_ψ(s, a|c), evaluated with ψ detached.
        obs: s_i, ``[M, obs_dim]``.
        context: c_i, ``[M, context_dim]`` (detached here).
        pre_tanh: pre-tanh values u_i of the stored actions a_i = bias + scale·tanh(u_i),
            ``[M, act_dim]`` (detached here: they are samples, not functions of θ).
        alpha_temp: entropy temperature α.
        mask: optional ``[M]`` of valid trial states.

    Returns:
        A scalar surrogate to maximise.
    """
    _check_param_names(policy, params, "score_adaptation_objective")
    context, pre_tanh = context.detach(), pre_tanh.detach()
    log_prob = policy_log_prob(policy, params, obs, context, pre_tanh)
    action = policy.action_bias + policy.action_scale * torch.tanh(pre_tanh)
    q = _critic_values(q_net, obs, action, context)
    weight = soft_value_target(q, log_prob, alpha_temp).detach()  # the ⊥ of eq. (12)
    return masked_mean(log_prob * weight, mask)


# --------------------------------------------------------------------------- the step U(θ, D)


def adapt(
    params: Params,
    inner_objective: Callable[[Params], torch.Tensor],
    inner_lr: float,
    first_order: bool = False,
) -> Params:
    """Eq. (5): θ' = U(θ, D) = θ + inner_lr · ∇_θ J_inner(θ).

    One gradient-ascent step. With ``first_order=False`` the gradient is taken with
    ``create_graph=True``, so θ' is a differentiable function of θ and backpropagating a loss on
    θ' applies ∇_θ θ' = I + inner_lr ∇²_θ J_inner (eq. (4)). With ``first_order=True`` the step is
    detached: θ' = θ + inner_lr · (∇_θ J_inner)_⊥, whose Jacobian in θ is the identity.

    Gradients are computed even inside ``torch.no_grad()`` (evaluation still has to adapt).

    Args:
        params: θ, ``{name: tensor}``; every tensor must require grad.
        inner_objective: ``params -> scalar`` to maximise, which must use the given tensors
            (e.g. through ``functional_call``), e.g. :func:`reparam_adaptation_objective`.
        inner_lr: step size (the paper's α in (5)); finite float or 0-d tensor.
        first_order: drop the second-order term.

    Returns:
        θ' as a NEW dict with the same names and shapes.

    Raises:
        ValueError: empty ``params``, a tensor not requiring grad, a non-scalar objective, an
            objective that does not depend on some of ``params`` (usually: it was computed with
            the module's own parameters instead of the dict), or a non-finite ``inner_lr``.
    """
    _check_inner_lr(inner_lr)
    if not isinstance(params, Mapping) or not params:
        raise ValueError("adapt needs a non-empty dict of parameters")
    names = list(params)
    frozen = [name for name in names if not params[name].requires_grad]
    if frozen:
        raise ValueError(f"adapt: parameters {frozen} do not require grad")
    with torch.enable_grad():
        objective = inner_objective(params)
        if not isinstance(objective, torch.Tensor) or objective.dim() != 0:
            shape = tuple(objective.shape) if isinstance(objective, torch.Tensor) else objective
            raise ValueError(f"adapt: the inner objective must be a scalar tensor, got {shape}")
        grads = torch.autograd.grad(
            objective,
            [params[name] for name in names],
            create_graph=not first_order,
            allow_unused=True,
        )
    unused = [name for name, g in zip(names, grads, strict=True) if g is None]
    if unused:
        raise ValueError(
            f"adapt: the inner objective does not depend on parameters {unused}; evaluate the "
            "network with functional_call(module, params, ...) on the params given to it"
        )
    if first_order:
        grads = [g.detach() for g in grads]
    return {name: params[name] + inner_lr * g for name, g in zip(names, grads, strict=True)}




@dataclass(frozen=True)
class TrialBuffers:
    """N tasks' trial buffers D_i: states, contexts, the stored ε (``"reparam"``) or pre-tanh
    actions (``"score"``) as ``noise``, each ``[N, M, ·]``, and an optional ``[N, M]`` mask."""

    obs: torch.Tensor
    context: torch.Tensor
    noise: torch.Tensor
    mask: torch.Tensor | None = None

    def __getitem__(self, tasks) -> TrialBuffers:
        """The buffers of some tasks (an int gives one task's ``[M, ·]``, a slice a group)."""
        mask = None if self.mask is None else self.mask[tasks]
        return TrialBuffers(self.obs[tasks], self.context[tasks], self.noise[tasks], mask)


@dataclass(frozen=True)
class AdaptationStep:
    """How θ' = U(θ, D) is taken: the networks, both step sizes, the estimator and its order."""

    policy: nn.Module
    q_net: nn.Module
    inner_lr: float
    alpha_temp: float
    estimator: str = "reparam"
    first_order: bool = False


def _check_adaptation(step: AdaptationStep, data: TrialBuffers, what: str) -> Params:
    """Validate a step on N tasks' buffers (both :func:`adapt_tasks` paths); returns θ."""
    _check_inner_lr(step.inner_lr)
    if step.estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be 'reparam' or 'score', got {step.estimator!r}")
    n_tasks = data.obs.shape[0]
    for name, t in (("context", data.context), ("actions_noise", data.noise),
                    ("mask", data.mask)):
        if t is not None and t.shape[0] != n_tasks:
            raise ValueError(f"{name} has {t.shape[0]} tasks, obs has {n_tasks}")
    theta = dict(step.policy.named_parameters())
    frozen = [name for name, p in theta.items() if not p.requires_grad]
    if frozen:
        raise ValueError(f"{what}: parameters {frozen} do not require grad")
    return theta


def adapt_task(theta: Params, step: AdaptationStep, data: TrialBuffers) -> Params:
    """The per-task reference of eq. (11) on one trial buffer D (``data`` of one task,
    ``[M, ·]``): :func:`adapt` with the estimator's per-task reference objective; training runs
    :func:`adapt_task_group`, tested against it."""
    inner = ESTIMATORS[step.estimator].reference

    def objective(params):
        return inner(params, step.policy, step.q_net, data.obs, data.context, data.noise,
                     step.alpha_temp, data.mask)

    return adapt(theta, objective, step.inner_lr, first_order=step.first_order)


def adapt_tasks_reference(step: AdaptationStep, data: TrialBuffers) -> Params:
    """The plain per-task loop of eq. (17), one :func:`adapt_task` each: the test oracle that
    :func:`adapt_tasks` must agree with (same arguments and return)."""
    theta = _check_adaptation(step, data, "adapt_tasks_reference")
    adapted = [adapt_task(theta, step, data[i]) for i in range(data.obs.shape[0])]
    return {name: torch.stack([a[name] for a in adapted]) for name in theta}


#: Trial states per batched pass of :func:`adapt_tasks`: tasks are grouped to about this many,
#: so that a pass's activations (rows × 256 floats per layer) stay in a CPU core's cache.
ROWS_PER_PASS = 2048


def adapt_tasks(step: AdaptationStep, data: TrialBuffers) -> Params:
    """Eq. (17): θ'_i = U(θ, D_i) for the N tasks of a meta-batch (``estimator="score"``: eq.
    (12)'s step instead).

    Algorithm 1, line 6: each task i is adapted from the policy's own θ on its own trial buffer
    D_i with eq. (15)'s reparameterized gradient on the stored ε.

    Many steps are taken with one forward and one backward pass: θ is expanded to copies
    θ_1..θ_G (a view, ∂θ_i/∂θ = I), task i's objective J_i is evaluated under θ_i only (batched
    matmuls, :func:`batched_policy`), and the gradient of Σ_i J_i(θ_i) with respect to the
    copies is, block by block, ∇J_i(θ_i) = ∇_θ J_i(θ): exactly the gradients of eq. (17). So
    θ'_i = θ_i + inner_lr ∇J_i is, value and graph, the step :func:`adapt` takes per task (the
    plain loop :func:`adapt_tasks_reference`; a test checks both against each other). Tasks go
    in groups of about :data:`ROWS_PER_PASS` trial states (one pass over all 20 × 400 states of
    a cheetah meta-batch measured slower than the loop on a CPU with 2 MB of L2 per core).

    Args:
        step: how the step is taken (:class:`AdaptationStep`): the meta-policy ``policy``
            (θ = ``dict(policy.named_parameters())``), Q_ψ(s, a|c) ``q_net`` (no gradient
            reaches ψ), the step size ``inner_lr`` (the paper's α in (5)/(17)), the entropy
            temperature ``alpha_temp``, the ``estimator`` ("reparam": eq. (17), the paper's
            choice; "score": eq. (12)) and ``first_order`` (detach the step, see :func:`adapt`).
        data: the trial buffers (:class:`TrialBuffers`): states ``obs`` ``[N, M, obs_dim]``
            (M = K·H), their contexts ``[N, M, context_dim]`` (no gradient reaches the
            encoder), ``noise``: the stored ε ``[N, M, act_dim]`` for "reparam", the stored
            pre-tanh actions for "score", and an optional ``[N, M]`` mask of valid trial states.

    Returns:
        Stacked θ': ``{name: tensor [N, *param.shape]}``; with ``inner_lr = 0`` each slice is θ.
    """
    theta = _check_adaptation(step, data, "adapt_tasks")
    group = max(1, ROWS_PER_PASS // max(1, data.obs.shape[1]))
    parts = [adapt_task_group(theta, step, data[start:start + group])
             for start in range(0, data.obs.shape[0], group)]
    if len(parts) == 1:
        return parts[0]
    return {k: torch.cat([part[k] for part in parts]) for k in theta}


def adapt_task_group(theta: Params, step: AdaptationStep, data: TrialBuffers) -> Params:
    """Eq. (11) for a group of tasks: θ'_i = θ_i + inner_lr ∇_θ E_{s∼D_i, a∼π_θ}[Q(s, a|c) −
    α log π_θ(a|s, c)], one forward and one backward pass for all of them.

    θ is expanded to copies θ_1..θ_G (views, ∂θ_i/∂θ = I) and :func:`adapt` (eq. (5)) steps on
    Σ_i J_i(θ_i), the estimator's objective of each task under its own copy, whose gradient in
    θ_i is ∇J_i alone."""
    n = data.obs.shape[0]
    objectives = ESTIMATORS[step.estimator].objectives
    with torch.enable_grad():  # the copies carry the graph even where the caller has none
        copies = {k: v.unsqueeze(0).expand(n, *v.shape) for k, v in theta.items()}

    def summed(params: Params) -> torch.Tensor:
        return objectives(params, step.policy, step.q_net, data.obs, data.context, data.noise,
                          step.alpha_temp, data.mask).sum()

    return adapt(copies, summed, step.inner_lr, first_order=step.first_order)


def reparam_adaptation_objectives(
    stacked_params: Params, policy: nn.Module, q_net: nn.Module, obs: torch.Tensor,
    context: torch.Tensor, eps: torch.Tensor, alpha_temp: float,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. (15) per task: ``[N]``, task i's (1/|D_i|) Σ_j [Q(s_ij, a_ij|c_ij) − α log π_θi(a_ij|
    s_ij, c_ij)], a_ij = μ_θi(ε_ij), under its own θ_i = ``stacked_params[·][i]``.

    The reparameterized soft value of eq. (6) on each task's trial buffer, the stored noise ε
    reused (a_ij is the stored action at the current θ): the sum inside eq. (17). Its gradient is
    eq. (17)'s inner gradient, its Hessian the unbiased eq. (16). Q is evaluated with ψ and the
    contexts detached, so only θ receives gradient. Shapes: ``obs`` ``[N, M, obs_dim]``,
    ``context`` ``[N, M, context_dim]``, ``eps`` ``[N, M, act_dim]``, ``mask`` ``[N, M]``."""
    context = context.detach()
    action, log_prob, _ = batched_policy(policy, stacked_params, obs, context, eps)
    q = _critic_values(q_net, obs, action, context)
    return soft_value_objective(q, log_prob, alpha_temp, mask, dim=1)


def score_adaptation_objectives(
    stacked_params: Params, policy: nn.Module, q_net: nn.Module, obs: torch.Tensor,
    context: torch.Tensor, pre_tanh: torch.Tensor, alpha_temp: float,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. (12) per task: ``[N]``, task i's surrogate (1/M) Σ_j log π_θi(a_ij|s_ij, c_ij) ·
    (Q(s_ij, a_ij|c_ij) − α log π_θi)_⊥ under its own θ_i.

    Its gradient is the score-function (VPG) estimate of ∇_θ J^SAC for the stored actions (given
    by their pre-tanh values, fixed samples); the ⊥ is the ``.detach()`` of the weight, so only
    the gradient is meaningful. Differentiated a second time it gives eq. (14), which misses the
    ∇log π ∇log π^T and entropy terms of the true Hessian (:mod:`kshot_paper.bias`)."""
    context, pre_tanh = context.detach(), pre_tanh.detach()
    log_prob = batched_policy_log_prob(policy, stacked_params, obs, context, pre_tanh)
    action = policy.action_bias + policy.action_scale * torch.tanh(pre_tanh)
    q = _critic_values(q_net, obs, action, context)
    weight = soft_value_target(q, log_prob, alpha_temp).detach()  # the ⊥ of eq. (12)
    return masked_mean(log_prob * weight, mask, dim=1)


@dataclass(frozen=True)
class Estimator:
    """One estimator of the adaptation gradient: everything the step needs to know of it.

    ``objectives`` is the per-task objective over stacked parameters that training runs
    (``[N]``), ``reference`` its one-task version, the test oracle; ``noise`` names the stored
    sample of the trial phase it reads (``"eps"``: the ε of a = μ_θ(ε); ``"pre_tanh"``: the
    action before its tanh); ``equation`` is the paper's number of the step it gives."""

    objectives: Callable[..., torch.Tensor]
    reference: Callable[..., torch.Tensor]
    noise: str
    equation: str


#: The adaptation estimators by their ``adaptation`` config value.
ESTIMATORS: dict[str, Estimator] = {
    "reparam": Estimator(reparam_adaptation_objectives, reparam_adaptation_objective, "eps",
                         "17"),
    "score": Estimator(score_adaptation_objectives, score_adaptation_objective, "pre_tanh",
                       "12"),
}


# --------------------------------------------------------------------------- N policies at once


def _check_stacked(policy: nn.Module, stacked_params: Params, n_tasks: int, what: str) -> None:
    _check_param_names(policy, stacked_params, what)
    shapes = dict(policy.named_parameters())
    for name, p in stacked_params.items():
        if tuple(p.shape) != (n_tasks, *shapes[name].shape):
            raise ValueError(
                f"{what}: stacked parameter {name!r} has shape {tuple(p.shape)}, expected "
                f"{(n_tasks, *shapes[name].shape)} for {n_tasks} tasks"
            )


def _has_stacked_path(policy: nn.Module) -> bool:
    """Our policy class with a plain ReLU MLP body: N parameter sets go through batched matmuls
    (:func:`~kshot_paper.networks.stacked_mlp`) instead of a ``vmap`` over ``functional_call``."""
    return type(policy) is SquashedGaussianPolicy and is_plain_mlp(policy.body)


def _stacked_mean_log_std(policy, stacked_params: Params, obs, context):
    """``policy.mean_log_std`` under N parameter sets (``[N, ...]`` inputs)."""
    body = {name[len("body."):]: p for name, p in stacked_params.items()}
    out = stacked_mlp(policy.body, body, torch.cat([obs, context], dim=-1))
    return policy.split_output(out)


def batched_policy(
    policy: nn.Module,
    stacked_params: Params,
    obs: torch.Tensor,
    context: torch.Tensor,
    eps: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """π_{θ'_i}(·|s, c) for N parameter sets at once.

    Task i's inputs are acted on by its own θ'_i (``stacked_params[name][i]``). Our policy runs
    as one batched matmul per layer (:func:`~kshot_paper.networks.stacked_mlp`); any other
    module as a ``vmap`` over ``functional_call`` (the same numbers, more overhead per call).

    Args:
        policy: the policy (structure and action bounds).
        stacked_params: ``{name: [N, *shape]}``, e.g. from :func:`adapt_tasks`.
        obs: ``[N, ..., obs_dim]`` (``[N, T, ·]`` for trajectories, ``[N, ·]`` for one step).
        context: ``[N, ..., context_dim]``.
        eps: ``[N, ..., act_dim]``.

    Returns:
        ``(action [N, ..., act_dim], log_prob [N, ...], pre_tanh [N, ..., act_dim])``.
    """
    _check_stacked(policy, stacked_params, obs.shape[0], "batched_policy")
    if _has_stacked_path(policy):
        mean, log_std = _stacked_mean_log_std(policy, stacked_params, obs, context)
        return squashed_gaussian(mean, log_std, eps, policy.action_scale, policy.action_bias)

    def one_task(params, o, c, e):
        return functional_call(policy, params, (o, c, e))

    return vmap(one_task)(stacked_params, obs, context, eps)


def batched_policy_log_prob(
    policy: nn.Module,
    stacked_params: Params,
    obs: torch.Tensor,
    context: torch.Tensor,
    pre_tanh: torch.Tensor,
) -> torch.Tensor:
    """log π_{θ'_i}(a|s, c) of stored actions (pre-tanh values) for N parameter sets at once.

    Shapes as in :func:`batched_policy`; returns ``[N, ...]``.
    """
    _check_stacked(policy, stacked_params, obs.shape[0], "batched_policy_log_prob")
    if _has_stacked_path(policy):
        mean, log_std = _stacked_mean_log_std(policy, stacked_params, obs, context)
        return squashed_gaussian_log_prob(mean, log_std, pre_tanh, policy.action_scale)

    def one_task(params, o, c, u):
        return policy_log_prob(policy, params, o, c, u)

    return vmap(one_task)(stacked_params, obs, context, pre_tanh)


# --------------------------------------------------------------------------- outer objectives


def critic_meta_objective(
    stacked_params: Params,
    policy: nn.Module,
    q_net: nn.Module,
    obs: torch.Tensor,
    context: torch.Tensor,
    eps: torch.Tensor,
    alpha_temp: float,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The critic's J^{K-shot}(θ) of eqs. (5)/(17): (1/N) Σ_i mean_t [Q − α log π_θ'_i](s_it, a_it).

    The outer objective estimated by the critic: the reparameterized soft value (eq. (6)) of each
    adapted policy π_θ'_i, a_it = μ_θ'_i(ε_it; s_it|c_it), on its own test-phase states, averaged
    over valid steps within a task, then over tasks. It reaches θ through θ'_i; Q has ψ detached
    and the contexts are detached, so only θ gets gradient. Lower variance than
    :func:`reinforce_meta_objective`, biased by the critic's error.

    Args:
        stacked_params: θ'_i, ``{name: [N, *shape]}`` (from :func:`adapt_tasks`).
        policy: the policy (structure).
        q_net: Q_ψ(s, a|c).
        obs: test-phase states, ``[N, T, obs_dim]``.
        context: their contexts, ``[N, T, context_dim]``.
        eps: fresh noise, ``[N, T, act_dim]``.
        alpha_temp: entropy temperature α.
        mask: optional ``[N, T]`` of valid steps. A task with no valid step counts as 0.

    Returns:
        A scalar to maximise.
    """
    context = context.detach()
    action, log_prob, _ = batched_policy(policy, stacked_params, obs, context, eps)
    q = _critic_values(q_net, obs, action, context)
    if mask is None:  # every task has T steps: the mean over tasks of the per-task means
        return soft_value_objective(q, log_prob, alpha_temp)
    return soft_value_objective(q, log_prob, alpha_temp, mask, dim=1).mean()


def reinforce_meta_objective(
    stacked_params: Params,
    policy: nn.Module,
    obs: torch.Tensor,
    context: torch.Tensor,
    pre_tanh: torch.Tensor,
    returns_to_go: torch.Tensor,
    mask: torch.Tensor | None = None,
    baseline: str = "mean",
) -> torch.Tensor:
    """Eq. (4) with (2): surrogate (1/N) Σ_i Σ_t log π_θ'_i(a_it|s_it, c_it) · (G_it − b_t)_⊥.

    Its gradient in θ (through θ'_i) is the score-function meta-gradient of eq. (4),
    (1/N) Σ_i Σ_t ∇_θ' log π_θ'_i(a_it|·) (G_it − b_t) · ∇_θ θ'_i, with G_it = Σ_{t'≥t} r_it' the
    reward-to-go of the test-phase trajectory of task i (pass it discounted if you want γ).
    Sum over time, mean over tasks, as in eq. (2): the scale grows with T, unlike
    :func:`critic_meta_objective`.

    Baseline ``"mean"``: b_t = the mean of G_it over the tasks valid at step t (a per-time-step
    mean over tasks, which needs N ≥ 2; each task's own return enters its baseline with weight
    1/N, a small bias accepted for simplicity). ``"none"``: b_t = 0. The advantage is detached.

    Args:
        stacked_params: θ'_i, ``{name: [N, *shape]}``.
        policy: the policy (structure).
        obs: test-phase states, ``[N, T, obs_dim]``.
        context: their contexts, ``[N, T, context_dim]`` (detached here).
        pre_tanh: pre-tanh values of the actions taken, ``[N, T, act_dim]`` (detached here).
        returns_to_go: G_it, ``[N, T]``.
        mask: optional ``[N, T]`` of valid steps (padding after an episode's end).
        baseline: "mean" or "none".

    Returns:
        A scalar surrogate to maximise (only its gradient is meaningful).
    """
    n_tasks = obs.shape[0]
    if returns_to_go.shape != obs.shape[:2]:
        raise ValueError(
            f"returns_to_go shape {tuple(returns_to_go.shape)} != {tuple(obs.shape[:2])}"
        )
    valid = torch.ones_like(returns_to_go) if mask is None else mask.to(returns_to_go.dtype)
    if valid.shape != returns_to_go.shape:
        raise ValueError(f"mask shape {tuple(valid.shape)} != {tuple(returns_to_go.shape)}")
    returns_to_go = returns_to_go.detach()
    if baseline == "mean":
        if n_tasks < 2:
            raise ValueError("baseline='mean' needs N >= 2 tasks (with N = 1 the advantage is 0)")
        b = (returns_to_go * valid).sum(0) / valid.sum(0).clamp_min(1.0)
    elif baseline == "none":
        b = torch.zeros_like(returns_to_go[0])
    else:
        raise ValueError(f"baseline must be 'mean' or 'none', got {baseline!r}")
    advantage = ((returns_to_go - b) * valid).detach()
    log_prob = batched_policy_log_prob(
        policy, stacked_params, obs, context.detach(), pre_tanh.detach()
    )
    return (log_prob * advantage).sum(1).mean()
