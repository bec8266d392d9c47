"""Algorithm 1 (K-shot meta-RL) end to end, and the references that share its code path.

:meth:`KShotTrainer.iterate` is one pass of the paper's loop (:mod:`kshot_paper.train` repeats
it); each line calls one method of :class:`KShotTrainer` named after a step of Algorithm 1::

    sample N tasks                       -> sample_tasks
    sample K trajectories with μ_θ       -> sample_trials          (line 5)
    θ'_i = U(θ, D̂_i) by eq. (17)          -> adapt                  (line 6)
    run the adapted policy               -> run_adapted            (line 7)
    meta-gradient of J^{K-shot}, θ step  -> meta_update            (lines 8, 12)
    L^Q, L^V steps for ψ, η, φ           -> critic_update          (lines 9-10, 13-15)
    η' ← (1 − δ) η' + δ η                -> inside critic_update   (line 16)

What is not a step of Algorithm 1 lives apart, and :class:`KShotTrainer` inherits it:
:class:`~kshot_paper.trainer_state.TrainerState` builds the parts of a run from its config
(environments, networks, optimizers, α, the replay buffer, the random streams), draws the noise
and the reset seeds, checks that losses and parameters stay finite and saves and restores the
checkpoint state; :class:`~kshot_paper.replay_updates.ReplayUpdates` holds the off-policy
additions run inside the critic loop (critic steps on transition batches, the replay
meta-updates); :class:`~kshot_paper.critic_check.CriticCheck` the critic diagnostic.

The references run through the same methods: ``adaptation=none`` skips the gradient step
(θ' = θ, context only), ``adaptation=score`` adapts with eq. (12), ``method=oracle`` replaces
the LSTM context by the true task's features (and does not adapt), ``method=random`` acts
uniformly and learns nothing. Every method uses the same environment-step budget per iteration:
N·(K + 1)·H.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from kshot_paper import adaptation as adapt_eqs
from kshot_paper import objectives
from kshot_paper.critic_check import CriticCheck
from kshot_paper.networks import soft_update
from kshot_paper.replay import Transitions, bootstrap_inputs, concat_phases
from kshot_paper.replay_updates import ReplayUpdates

# the rules live in kshot_paper.rules; these names stay importable from here too
from kshot_paper.rules import (  # noqa: F401
    CONFIG_RULES,
    PRESET_NAMES,
    SEED_LIMIT,
    ConfigError,
    Rule,
    check_env_kwargs,
    check_keys_and_seed,
    check_memory,
    config_error,
    memory_estimate,
    validate_config,
)
from kshot_paper.sampler import (
    EncoderContext,
    NonFiniteActionError,
    OracleContext,
    Phase,
    PhaseSpec,
    sample_phase,
    uniform_random_actor,
)
from kshot_paper.syncs import host_read, to_device, to_host
from kshot_paper.trainer_state import (  # noqa: F401 (the checks stay importable from here)
    NonFiniteError,
    TrainerState,
    check_finite,
    check_finite_parameters,
    read_logged,
)


class KShotTrainer(TrainerState, ReplayUpdates, CriticCheck):
    """Algorithm 1 on the parts of one run (:class:`~kshot_paper.trainer_state.TrainerState`
    builds them from the config); one method per step."""

    # -- pieces shared by training and evaluation -------------------------------------------
    @property
    def alpha(self) -> float:
        """The entropy temperature α of eqs. (6)-(10), (12), (17) right now."""
        if self.cfg["target_entropy"] is None:
            return self.cfg["alpha_temp"]
        return float(self.log_alpha.detach().exp())

    def temperature_update(self, log_probs: torch.Tensor, mask: torch.Tensor) -> dict:
        """SAC v2's α step (an addition to the paper, which fixes α): raise α when the policy's
        entropy −E[log π] is below the target, lower it when above. No-op for a fixed α."""
        if self.cfg["target_entropy"] is None:
            return {}
        gap = (log_probs.detach() + self.entropy_target)[mask]
        loss = -(self.log_alpha * gap).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.alpha_opt.step()
        self.checks.parameters(self._at("the temperature step"), log_alpha=self.log_alpha)
        return {"alpha": self.alpha, "entropy": -log_probs.detach()[mask].mean()}

    def _context_source(self, envs, tasks):
        """The sampler's contexts, on the host: the true task's features, or φ's host copy."""
        if self.oracle:
            feats = np.stack([envs[0].unwrapped.task_features(t) for t in tasks])
            return OracleContext(torch.as_tensor(feats, dtype=torch.float32))
        return EncoderContext(self.host_encoder)

    def _actor(self, params=None, deterministic=False) -> Callable:
        """μ_θ (``params=None``) or the N adapted policies θ'_i (stacked ``params``, on the
        host), acting with the host copy of π."""
        if self.cfg["method"] == "random":
            return uniform_random_actor(self.action_low, self.action_high, self.rngs.torch)

        def act(obs, ctx, eps):
            eps = torch.zeros_like(eps) if deterministic else eps
            if params is None:
                return self.host_policy(obs, ctx, eps)
            out = adapt_eqs.batched_policy(self.host_policy, params, obs[:, None], ctx[:, None],
                                           eps[:, None])
            return tuple(x[:, 0] for x in out)

        return act

    def stacked_theta(self, n: int) -> dict[str, torch.Tensor]:
        """θ repeated for n tasks (views, still attached to θ): the shape of a stacked θ'."""
        return {k: v.unsqueeze(0).expand(n, *v.shape) for k, v in self.policy.named_parameters()}

    # -- Algorithm 1, one method per line ----------------------------------------------------
    def sample_tasks(self, n: int) -> list[dict]:
        """Line 4: T_i ~ P(T), drawn from the meta-training tasks."""
        idx = self.rngs.np.integers(0, len(self.train_tasks), size=n)
        return [self.train_tasks[i] for i in idx]

    def sample_trials(self, envs, tasks, deterministic=False):
        """Line 5: K trajectories per task with μ_θ, the context carried across episodes.

        The pending finiteness checks first (no NaN reaches an environment); the sampler acts
        on the host, with θ and φ copied there; the phase comes back on the device."""
        self.checks.flush()
        self.refresh_host_copies()
        source = self._context_source(envs, tasks)
        context, state = source.initial(len(envs))
        spec = PhaseSpec(self.cfg["trials"], self.cfg["horizon"],
                         self._seeds(self.cfg["trials"], len(envs)), self._noise, tasks,
                         clock=self._clock(0))
        try:
            phase, state, context = sample_phase(
                envs, self._actor(deterministic=deterministic), source, state, context, spec)
        except NonFiniteActionError as err:
            raise NonFiniteError(f"{err} in {self._at('the trials of θ')}") from err
        return phase.to(self.device), (source, state, context)

    def adapt(self, trial: Phase, create_graph: bool | None = None) -> dict[str, torch.Tensor]:
        """Line 6: θ'_i = U(θ, D̂_i) by eq. (17) (or eq. (12)) on exactly the K·H trial states."""
        if self.cfg["adaptation"] == "none":
            return self.stacked_theta(trial.n_tasks)
        estimator = self.cfg["adaptation"]
        noise = getattr(trial, adapt_eqs.ESTIMATORS[estimator].noise)  # ε or the pre-tanh action
        first_order = self.cfg["first_order"] if create_graph is None else not create_graph
        adapted = adapt_eqs.adapt_tasks(
            adapt_eqs.AdaptationStep(self.policy, self.q_net, self.cfg["inner_lr"], self.alpha,
                                     estimator, first_order),
            adapt_eqs.TrialBuffers(trial.obs, trial.context, noise, trial.valid))
        eq = adapt_eqs.ESTIMATORS[estimator].equation
        self.checks.values(self._at(f"the adaptation step θ' (eq. {eq})"),
                           **{f"θ'[{k}]": v.detach() for k, v in adapted.items()})
        return adapted

    def run_adapted(self, envs, params, carry, deterministic=False, seeds=None):
        """Line 7: one test episode per task with θ'_i, the context continuing from the trials
        (after the pending finiteness checks; θ'_i copied to the host in one transfer)."""
        self.checks.flush()
        source, state, context = carry
        seeds = self._seeds(1, len(envs)) if seeds is None else seeds
        detached = {k: v.detach() for k, v in params.items()}
        if self.host_policy is not self.policy:  # (on a GPU)
            detached = dict(zip(detached, to_host(list(detached.values())), strict=True))
        spec = PhaseSpec(1, self.cfg["horizon"], seeds, self._noise,
                         clock=self._clock(self.cfg["trials"]))
        try:
            phase, _, _ = sample_phase(envs, self._actor(detached, deterministic), source,
                                       state, context, spec)
        except NonFiniteActionError as err:  # θ' finite, but its actions are not
            raise NonFiniteError(f"{err} in {self._at('the test episode of θ′')}: the "
                                 f"adaptation step (inner_lr={self.cfg['inner_lr']:g}) took θ "
                                 "where π overflows") from err
        return phase.to(self.device)

    def _clock(self, episodes_done: int) -> tuple[int, int] | None:
        """``sequence_clock``: steps of the task's sequence before this phase, and in all."""
        if not self.cfg["sequence_clock"]:
            return None
        h = self.cfg["horizon"]
        return episodes_done * h, (self.cfg["trials"] + 1) * h

    def meta_update(self, params, trial: Phase, test: Phase) -> dict[str, torch.Tensor]:
        """Lines 8 and 12: ∇_θ J^{K-shot}(θ) through θ' (eq. 5), then θ ← θ + β·(task mean).
        Returns what it logs as 0-d tensors (:meth:`iterate` reads them all at once)."""
        cfg = self.cfg
        if cfg["outer_estimator"] == "critic":
            j_meta = adapt_eqs.critic_meta_objective(
                params, self.policy, self.q_net, test.obs, test.context, test.eps,
                self.alpha, mask=test.valid)
        else:
            j_meta = adapt_eqs.reinforce_meta_objective(
                params, self.policy, test.obs, test.context, test.pre_tanh,
                test.returns_to_go(), mask=test.valid)
        objective = j_meta
        j_explore = torch.zeros((), device=self.device)
        if cfg["explore_weight"] > 0:
            j_explore = adapt_eqs.critic_meta_objective(
                self.stacked_theta(trial.n_tasks), self.policy, self.q_net, trial.obs,
                trial.context, trial.eps, self.alpha, mask=trial.valid)
            objective = objective + cfg["explore_weight"] * j_explore
        self.checks.values(self._at("the meta-objective (eq. 5/17)"), meta_objective=objective)
        self.policy_opt.zero_grad(set_to_none=True)
        (-objective).backward()
        self._clip(self.policy.parameters())
        self.policy_opt.step()
        self.checks.parameters(self._at("the meta-update (eq. 5/17)"), policy=self.policy)
        with torch.no_grad():
            _, log_probs, _ = self.policy(trial.obs, trial.context, trial.eps)
        temperature = self.temperature_update(log_probs, trial.valid)
        step = sum(((params[k] - v) ** 2).sum(dim=tuple(range(1, v.dim() + 1)))
                   for k, v in self.policy.named_parameters())
        return {"loss/meta": -j_meta.detach(), "loss/explore": -j_explore.detach(),
                "adapt/step_norm": step.detach().sqrt().mean(), **temperature}

    def replay_batch(self) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Line 9: whole task sequences from D, contexts recomputed by the current encoder.

        Returns the batch and ``[B, L + 1, C]`` contexts (``[:, t]`` before transition t). The
        batch goes to the device in one transfer and keeps its host tensors as ``batch["host"]``,
        from which Python reads what it needs to know of the batch (its lengths, its masks).
        """
        host = self.replay.sample(self.cfg["batch_sequences"], self.rngs.np)
        batch = {**to_device(host, self.device), "host": host}
        if self.oracle:
            ctx_all = batch["task"][:, None].expand(-1, batch["mask"].shape[1] + 1, -1)
        else:
            ctx_all = self.encode(self.encoder, batch)
        return batch, ctx_all

    def critic_update(self, batch, ctx_all) -> dict[str, torch.Tensor]:
        """Lines 9-10, 13-16: L^Q (eq. 9) for ψ and φ, L^V (eq. 10) for η, soft update of η'.

        When some sequence of the batch ended early, Q, V, V̂ and π see its valid transitions
        only, gathered into one ``[n, ·]`` batch: the masked means of eqs. (9)-(10) are the plain
        means over them, and the padding costs nothing.
        """
        cfg = self.cfg
        mask = batch["mask"]
        c_t, c_next = ctx_all[:, :-1], ctx_all[:, 1:]
        boot_obs, not_done = bootstrap_inputs(batch, cfg["bootstrap_across_episodes"],
                                              cfg["finite_horizon"])
        if self.encoder_target is not None:  # the target's context from the target φ'
            with torch.no_grad():
                c_next = self.encode(self.encoder_target, batch)[:, 1:]
        eps = self._batch_noise(batch)
        step = Transitions(batch["obs"], batch["act"], batch["rew"], c_t, c_next, boot_obs,
                           not_done)
        if not self._all_valid(batch):
            where = self._valid_slots(batch)
            step, eps, mask = step.select(where), eps[where], None
        return self.critic_step(step, eps, mask)

    def critic_step(self, step: Transitions, eps: torch.Tensor,
                    mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """One step of L^Q (eq. 9) for ψ and φ and L^V (eq. 10) for η, then η' (line 16), on
        transitions of any leading shape (``mask``: which of them count; None: all). Returns
        the two losses as detached 0-d tensors, which :meth:`iterate` reads once an iteration."""
        cfg = self.cfg
        obs, act, rew, c_t = step.obs, step.act, step.rew, step.c_t
        c_next, boot_obs, not_done = step.c_next, step.boot_obs, step.not_done
        with torch.no_grad():
            v_next = self.v_target(boot_obs, c_next)
        loss_q = sum(objectives.q_loss(q_pred, cfg["reward_scale"] * rew, v_next,
                                       cfg["gamma"], not_done, mask=mask)
                     for q_pred in self.q_net.heads(obs, act, c_t))
        c_det = c_t.detach()
        with torch.no_grad():
            new_act, log_prob, _ = self.policy(obs, c_det, eps)
            q_new = self.q_net(obs, new_act, c_det)
        v_pred = self.v_net(obs, c_det)
        loss_v = objectives.value_loss(v_pred, q_new, log_prob, self.alpha, mask=mask)
        self.checks.values(self._at("the critic update (eqs. 9-10)"), loss_q=loss_q,
                           loss_v=loss_v)
        self.critic_opt.zero_grad(set_to_none=True)
        self.encoder_opt.zero_grad(set_to_none=True)
        (loss_q + loss_v).backward()
        self._clip([*self.q_net.parameters(), *self.v_net.parameters(),
                    *self.encoder.parameters()])
        self.critic_opt.step()
        self.encoder_opt.step()
        self.checks.parameters(self._at("the critic update (eqs. 9-10)"), q_net=self.q_net,
                               v_net=self.v_net, encoder=self.encoder)
        soft_update(self.v_target, self.v_net, cfg["delta"])
        if self.encoder_target is not None:
            soft_update(self.encoder_target, self.encoder, cfg["delta"])
        return {"loss/q": loss_q.detach(), "loss/v": loss_v.detach()}

    def _clip(self, params) -> None:
        if self.cfg["max_grad_norm"] > 0:
            torch.nn.utils.clip_grad_norm_(list(params), self.cfg["max_grad_norm"])

    # -- one iteration and the evaluation ----------------------------------------------------
    def iterate(self) -> dict[str, float]:
        """One pass of Algorithm 1's outer loop over N tasks."""
        cfg = self.cfg
        self.stage = f"iteration {self.iteration + 1}"
        self._encoded = None  # (transition batches) no encoding outlives its iteration
        tasks = self.sample_tasks(cfg["n_tasks"])
        trial, carry = self.sample_trials(self.envs, tasks)
        params = self.adapt(trial)
        test = self.run_adapted(self.envs, params, carry)
        feats = np.stack([self.envs[0].unwrapped.task_features(t) for t in tasks])
        host_seqs = concat_phases(trial.on_host(), test.on_host())  # the sampler's, on the host
        self.replay.add(host_seqs, feats)
        self.env_steps += trial.n_steps + test.n_steps
        metrics = {"train/test_return": _mean_return(test),
                   **_trial_returns(trial, "train/trial_return_")}
        if cfg["method"] != "random":
            metrics.update(self.critic_check(params, trial, test,
                                             to_device(host_seqs, self.device)))
            logged = {k: [v] for k, v in self.meta_update(params, trial, test).items()}
            for u in range(cfg["critic_updates"]):
                self.stage = (f"iteration {self.iteration + 1}, critic update {u + 1} of "
                              f"{cfg['critic_updates']}")
                meta = u < cfg["replay_meta_updates"] and cfg["outer_estimator"] == "critic"
                if cfg["batch_transitions"]:
                    update = self.transition_updates(meta, reuse=u % cfg["encoder_every"] > 0)
                else:
                    batch, ctx_all = self.replay_batch()
                    update = self.critic_update(batch, ctx_all)
                    if meta:
                        update.update(self.replay_meta_update(batch, ctx_all))
                for key, value in update.items():
                    logged.setdefault(key, []).append(value)
            metrics.update({key: float(np.mean(v)) for key, v in read_logged(logged).items()})
        self.checks.flush()
        self.iteration += 1
        return metrics

    def evaluation_tasks(self) -> list[dict]:
        """The ``n_eval_tasks`` tasks of an evaluation: the meta-test tasks, cycled."""
        n = self.cfg["n_eval_tasks"]
        return [self.test_tasks[i % len(self.test_tasks)] for i in range(n)]

    def evaluate(self) -> tuple[dict[str, float], list[dict]]:
        """Meta-test: K trials, adapt, test with θ' and with the unadapted θ from the same state."""
        cfg = self.cfg
        n = cfg["n_eval_tasks"]
        self.stage = f"the evaluation after iteration {self.iteration}"
        tasks = self.evaluation_tasks()
        trial, carry = self.sample_trials(self.eval_envs, tasks)
        params = self.adapt(trial, create_graph=False)
        seeds = self._seeds(1, n)
        det = cfg["eval_deterministic"]
        test = self.run_adapted(self.eval_envs, params, carry, det, seeds)
        test_un = self.run_adapted(self.eval_envs, self.stacked_theta(n), carry, det, seeds)
        metrics = {"test/return": _mean_return(test),
                   "test/return_unadapted": _mean_return(test_un),
                   **_trial_returns(trial, "trial/return_")}
        trial, test, test_un = trial.on_host(), test.on_host(), test_un.on_host()
        trajectories = []
        for i, task in enumerate(tasks):
            trajectories.append({
                "task": task,
                "trials": [_episode(trial, i, e) for e in range(trial.episodes)],
                "test": _episode(test, i, 0),
                "test_unadapted": _episode(test_un, i, 0),
            })
        return metrics, trajectories


def _mean_return(phase: Phase) -> float:
    """The mean return of a phase's episodes, read on the host."""
    return host_read(phase.on_host().episode_returns().mean(), "item")


def _trial_returns(phase: Phase, prefix: str) -> dict[str, float]:
    """``<prefix>k``: the mean return of trial episode k over the tasks, read on the host."""
    means = host_read(phase.on_host().episode_returns().mean(0), "tolist")
    return {f"{prefix}{k}": r for k, r in enumerate(means, start=1)}


def _episode(phase: Phase, task: int, episode: int) -> dict:
    """One episode of one task as plain lists (observations incl. the last one, rewards), read
    from the host phase."""
    sl = slice(episode * phase.horizon, (episode + 1) * phase.horizon)
    valid = phase.valid[task, sl]
    obs = phase.obs[task, sl][valid]
    last = phase.next_obs[task, sl][valid][-1:]
    return {"obs": host_read(torch.cat([obs, last]), "tolist"),
            "rewards": host_read(phase.rew[task, sl][valid], "tolist"),
            "return": host_read(phase.rew[task, sl][valid].sum(), "item")}
