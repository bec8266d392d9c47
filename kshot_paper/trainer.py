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
from kshot_paper.critic_check import compare_with_returns, soft_returns
from kshot_paper.networks import soft_update
from kshot_paper.replay import Transitions, bootstrap_inputs, concat_phases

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
from kshot_paper.trainer_state import (
    NonFiniteError,
    TrainerState,
    check_finite,
    check_finite_parameters,
)


class KShotTrainer(TrainerState):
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
        check_finite_parameters(self._at("the temperature step"), log_alpha=self.log_alpha)
        return {"alpha": self.alpha, "entropy": -float(log_probs.detach()[mask].mean())}

    def _context_source(self, envs, tasks):
        if self.oracle:
            feats = np.stack([envs[0].unwrapped.task_features(t) for t in tasks])
            return OracleContext(torch.as_tensor(feats, dtype=torch.float32,
                                                 device=self.device))
        return EncoderContext(self.encoder)

    def _actor(self, params=None, deterministic=False) -> Callable:
        """μ_θ (``params=None``) or the N adapted policies θ'_i (stacked ``params``)."""
        if self.cfg["method"] == "random":
            return uniform_random_actor(self.action_low, self.action_high, self.rngs.torch)

        def act(obs, ctx, eps):
            eps = torch.zeros_like(eps) if deterministic else eps
            if params is None:
                return self.policy(obs, ctx, eps)
            out = adapt_eqs.batched_policy(self.policy, params, obs[:, None], ctx[:, None],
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
        """Line 5: K trajectories per task with μ_θ, the context carried across episodes."""
        source = self._context_source(envs, tasks)
        context, state = source.initial(len(envs))
        spec = PhaseSpec(self.cfg["trials"], self.cfg["horizon"],
                         self._seeds(self.cfg["trials"], len(envs)), self._noise, tasks,
                         clock=self._clock(0), device=self.device)
        try:
            phase, state, context = sample_phase(
                envs, self._actor(deterministic=deterministic), source, state, context, spec)
        except NonFiniteActionError as err:
            raise NonFiniteError(f"{err} in {self._at('the trials of θ')}") from err
        return phase, (source, state, context)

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
        check_finite(self._at(f"the adaptation step θ' (eq. {eq})"),
                     **{f"θ'[{k}]": v.detach() for k, v in adapted.items()})
        return adapted

    def run_adapted(self, envs, params, carry, deterministic=False, seeds=None):
        """Line 7: one test episode per task with θ'_i, the context continuing from the trials."""
        source, state, context = carry
        seeds = self._seeds(1, len(envs)) if seeds is None else seeds
        detached = {k: v.detach() for k, v in params.items()}
        spec = PhaseSpec(1, self.cfg["horizon"], seeds, self._noise,
                         clock=self._clock(self.cfg["trials"]), device=self.device)
        try:
            phase, _, _ = sample_phase(envs, self._actor(detached, deterministic), source,
                                       state, context, spec)
        except NonFiniteActionError as err:  # θ' finite, but its actions are not
            raise NonFiniteError(f"{err} in {self._at('the test episode of θ′')}: the "
                                 f"adaptation step (inner_lr={self.cfg['inner_lr']:g}) took θ "
                                 "where π overflows") from err
        return phase

    def _clock(self, episodes_done: int) -> tuple[int, int] | None:
        """``sequence_clock``: steps of the task's sequence before this phase, and in all."""
        if not self.cfg["sequence_clock"]:
            return None
        h = self.cfg["horizon"]
        return episodes_done * h, (self.cfg["trials"] + 1) * h

    def meta_update(self, params, trial: Phase, test: Phase) -> dict[str, float]:
        """Lines 8 and 12: ∇_θ J^{K-shot}(θ) through θ' (eq. 5), then θ ← θ + β·(task mean)."""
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
        check_finite(self._at("the meta-objective (eq. 5/17)"), meta_objective=objective)
        self.policy_opt.zero_grad(set_to_none=True)
        (-objective).backward()
        self._clip(self.policy.parameters())
        self.policy_opt.step()
        check_finite_parameters(self._at("the meta-update (eq. 5/17)"), policy=self.policy)
        with torch.no_grad():
            _, log_probs, _ = self.policy(trial.obs, trial.context, trial.eps)
        temperature = self.temperature_update(log_probs, trial.valid)
        step = sum(((params[k] - v) ** 2).sum(dim=tuple(range(1, v.dim() + 1)))
                   for k, v in self.policy.named_parameters())
        return {"loss/meta": -float(j_meta.detach()), "loss/explore": -float(j_explore.detach()),
                "adapt/step_norm": float(step.detach().sqrt().mean()), **temperature}

    @torch.no_grad()
    def critic_check(self, params, trial: Phase, test: Phase,
                     seqs: dict[str, torch.Tensor] | None = None) -> dict[str, float]:
        """How far Q_ψ is from what the acting policies earned on this iteration's sequences.

        For every step of the trial ⊕ test sequence, the Monte-Carlo soft return
        G_t = s·r_t + Σ_{k≥1} γ^k (s·r_{t+k} − α log π(a_{t+k}|·)) (the target eq. (9) estimates,
        with π = μ_θ in the trials and θ'_i in the test; s the reward scale) against
        Q_ψ(s_t, a_t|c_t) of the action taken. Reported as means over trial and test states:
        ``critic/q_trial`` vs ``critic/return_trial``, ``critic/q_test`` vs ``critic/return_test``.
        Across-episode bootstrapping decides where the return stops: at the sequence's end, or
        (without it) at each episode's end, where the critic bootstraps instead, so the trial
        comparison is only made with it. A diagnostic, not used by any update. ``seqs`` is
        ``concat_phases(trial, test)`` if the caller has it already.
        """
        cfg = self.cfg
        seqs = concat_phases(trial, test) if seqs is None else seqs
        valid = seqs["valid"]
        q = self.q_net(seqs["obs"], seqs["act"], torch.cat([trial.context, test.context], 1))
        lp_trial = self.policy(trial.obs, trial.context, trial.eps)[1]
        lp_test = adapt_eqs.batched_policy(self.policy, params, test.obs, test.context,
                                           test.eps)[1]
        lp = torch.cat([lp_trial, lp_test], 1)
        stop = seqs["terminated"].clone()  # no bootstrap past a termination
        if not cfg["bootstrap_across_episodes"]:
            stop |= seqs["episode_end"]
        g = soft_returns(cfg["reward_scale"] * seqs["rew"], lp, valid, stop, self.alpha,
                         cfg["gamma"])
        cut = trial.obs.shape[1]
        parts = {"test": slice(cut, None)}
        if cfg["bootstrap_across_episodes"]:
            parts["trial"] = slice(None, cut)
        return compare_with_returns(q, g, valid, parts)

    def replay_batch(self) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Line 9: whole task sequences from D, contexts recomputed by the current encoder.

        Returns the batch and ``[B, L + 1, C]`` contexts (``[:, t]`` before transition t).
        """
        batch = self.replay.sample(self.cfg["batch_sequences"], self.rngs.np)
        batch = {k: v.to(self.device) for k, v in batch.items()}
        if self.oracle:
            ctx_all = batch["task"][:, None].expand(-1, batch["mask"].shape[1] + 1, -1)
        else:
            ctx_all = self.encoder.sequence(batch["obs"], batch["act"], batch["rew"],
                                            batch["next_obs"], batch["lengths"])
        return batch, ctx_all

    def critic_update(self, batch, ctx_all) -> dict[str, float]:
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
                c_next = self.encoder_target.sequence(batch["obs"], batch["act"], batch["rew"],
                                                      batch["next_obs"], batch["lengths"])[:, 1:]
        eps = self._batch_noise(batch)
        step = Transitions(batch["obs"], batch["act"], batch["rew"], c_t, c_next, boot_obs,
                           not_done)
        if not bool(mask.all()):
            step, eps, mask = step.select(mask), eps[mask], None
        return self.critic_step(step, eps, mask)

    def critic_step(self, step: Transitions, eps: torch.Tensor,
                    mask: torch.Tensor | None = None) -> dict[str, float]:
        """One step of L^Q (eq. 9) for ψ and φ and L^V (eq. 10) for η, then η' (line 16), on
        transitions of any leading shape (``mask``: which of them count; None: all)."""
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
        check_finite(self._at("the critic update (eqs. 9-10)"), loss_q=loss_q, loss_v=loss_v)
        self.critic_opt.zero_grad(set_to_none=True)
        self.encoder_opt.zero_grad(set_to_none=True)
        (loss_q + loss_v).backward()
        self._clip([*self.q_net.parameters(), *self.v_net.parameters(),
                    *self.encoder.parameters()])
        self.critic_opt.step()
        self.encoder_opt.step()
        check_finite_parameters(self._at("the critic update (eqs. 9-10)"), q_net=self.q_net,
                                v_net=self.v_net, encoder=self.encoder)
        soft_update(self.v_target, self.v_net, cfg["delta"])
        if self.encoder_target is not None:
            soft_update(self.encoder_target, self.encoder, cfg["delta"])
        return {"loss/q": float(loss_q.detach()), "loss/v": float(loss_v.detach())}

    def transition_batch(self, reuse: bool = False):
        """``batch_transitions`` independent transitions for one critic step (a PEARL-style
        batch, instead of every slot of ``batch_sequences`` whole sequences).

        The oracle's context needs no sequence: the transitions are drawn from the whole of D.
        With the LSTM context, ``batch_sequences`` sequences are drawn and encoded as in
        :meth:`replay_batch` (φ gets L^Q's gradient through them), and the transitions are
        drawn from their valid slots. ``reuse`` draws them from the sequences encoded last,
        their contexts detached: no LSTM pass, and φ does not move on that step (the cost of
        the encoding is shared by ``encoder_every`` critic steps). Returns the critic step's
        :class:`~kshot_paper.replay.Transitions` (flat ``[n, ·]``) and the sequences with their
        contexts (``None, None`` for the oracle), which the adapting methods' replay
        meta-update still needs whole.
        """
        cfg = self.cfg
        n, across = cfg["batch_transitions"], cfg["bootstrap_across_episodes"]
        if self.oracle:
            win = {k: v.to(self.device) for k, v in
                   self.replay.sample_transitions(n, self.rngs.np).items()}
            boot_obs, not_done = bootstrap_inputs(win, across, cfg["finite_horizon"])
            c = win["task"]
            step = Transitions(win["obs"][:, 0], win["act"][:, 0], win["rew"][:, 0], c, c,
                               boot_obs[:, 0], not_done[:, 0])
            return step, None, None
        if reuse and self._encoded is not None:
            batch, ctx_all, c_next, boot_obs, not_done = self._encoded
        else:
            batch, ctx_all = self.replay_batch()
            boot_obs, not_done = bootstrap_inputs(batch, across, cfg["finite_horizon"])
            c_next = ctx_all[:, 1:]
            if self.encoder_target is not None:
                with torch.no_grad():
                    c_next = self.encoder_target.sequence(
                        batch["obs"], batch["act"], batch["rew"], batch["next_obs"],
                        batch["lengths"])[:, 1:]
            self._encoded = (batch, ctx_all.detach(), c_next.detach(), boot_obs, not_done)
        slots = batch["mask"].nonzero()  # [valid, 2]: (sequence, t)
        pick = torch.from_numpy(self.rngs.np.integers(0, slots.shape[0], size=n))
        b, t = slots[pick.to(slots.device)].unbind(1)
        step = Transitions(batch["obs"][b, t], batch["act"][b, t], batch["rew"][b, t],
                           ctx_all[b, t], c_next[b, t], boot_obs[b, t], not_done[b, t])
        return step, batch, ctx_all

    def transition_updates(self, meta: bool, reuse: bool = False) -> dict[str, float]:
        """One critic step on :meth:`transition_batch` (``reuse``: of the sequences encoded
        last), then (``meta``) one θ step: SAC's own policy step J^SAC on the same states for
        a method that does not adapt (the oracle, context only), the replay meta-update on the
        whole sequences for one that does."""
        step, batch, ctx_all = self.transition_batch(reuse)
        eps = torch.randn(step.obs.shape[0], self.act_dim,
                          generator=self.rngs.torch).to(self.device)
        update = self.critic_step(step, eps)
        if meta and self.cfg["adaptation"] == "none":
            update.update(self.transition_policy_update(step.obs, step.c_t))
        elif meta:
            update.update(self.replay_meta_update(batch, ctx_all))
        return update

    def transition_policy_update(self, obs, ctx) -> dict[str, float]:
        """SAC's policy step on independent transitions: ascend J^SAC(θ) = mean of
        Q(s, ã) − α log π_θ(ã|s, c) (eq. 6, reparameterized) over them, contexts detached."""
        eps = torch.randn(obs.shape[0], self.act_dim, generator=self.rngs.torch).to(self.device)
        objective = adapt_eqs.critic_meta_objective(
            self.stacked_theta(1), self.policy, self.q_net, obs[None], ctx.detach()[None],
            eps[None], self.alpha)
        self._ascend_theta(objective, "the policy step (eq. 6)", "objective")
        return {"loss/meta_replay": -float(objective.detach())}

    def _ascend_theta(self, objective: torch.Tensor, where: str, name: str) -> None:
        """One Adam step of θ up ``objective``, refusing a non-finite objective or θ."""
        check_finite(self._at(where), **{name: objective})
        self.policy_opt.zero_grad(set_to_none=True)
        (-objective).backward()
        self._clip(self.policy.parameters())
        self.policy_opt.step()
        check_finite_parameters(self._at(where), policy=self.policy)

    def replay_meta_update(self, batch, ctx_all, split: bool = True) -> dict[str, float]:
        """Extra meta-updates from D (an off-policy addition to Algorithm 1, as PEARL trains
        from replay): θ'_i = U(θ, trial part of sequence i) by eq. (17), then the critic outer
        objective on its test part, plus ``explore_weight`` · J^SAC(θ) on the trial part.

        The stored sequences were sampled by older policies, so ε is drawn afresh (eq. 17's
        ε_i ~ N(0, 1)); the contexts are the current encoder's, detached. When no sequence of
        the batch ended early, its trial part is exactly the first K·H slots and its test part
        the rest: both are then cut out (``split``) rather than masked, which computes the
        same objectives (tested) on a quarter to three quarters of the states.
        """
        objective, j_meta = self.replay_meta_objective(batch, ctx_all, split)
        self._ascend_theta(objective, "the replay meta-update", "meta_objective")
        return {"loss/meta_replay": -float(j_meta.detach())}

    def replay_meta_objective(self, batch, ctx_all, split: bool = True, *,
                              adaptation: str | None = None, inner_lr: float | None = None,
                              first_order: bool | None = None):
        """The objective :meth:`replay_meta_update` ascends, and its critic part J_meta: a
        function of θ (the policy's parameters) through θ'_i. ``adaptation``, ``inner_lr`` and
        ``first_order`` override the config's (``kshot_paper.gradient_check`` compares the
        estimators on one batch); the draws of ε come from ``self.rngs.torch`` in the same
        order whatever they are.
        """
        cfg = self.cfg
        adaptation = cfg["adaptation"] if adaptation is None else adaptation
        inner_lr = cfg["inner_lr"] if inner_lr is None else inner_lr
        first_order = cfg["first_order"] if first_order is None else first_order
        ctx = ctx_all[:, :-1].detach()
        obs = batch["obs"]
        # every draw on the full shape, so that the split and the masked path see the same ε
        noise = self._batch_noise(batch) if adaptation != "none" else None
        eps = self._batch_noise(batch)
        cut = self._trial_length(batch) if split else None
        if cut is None:
            trial = test = slice(None)
            trial_mask = batch["mask"] & ~batch["is_test"]
            test_mask = batch["mask"] & batch["is_test"]
        else:
            trial, test = slice(None, cut), slice(cut, None)
            trial_mask = test_mask = None
        stacked = self.stacked_theta(ctx.shape[0])
        if adaptation == "none":
            params = stacked
        else:
            noise = noise[:, trial]  # the replay keeps ε; an estimator of pre-tanh actions
            if adapt_eqs.ESTIMATORS[adaptation].noise == "pre_tanh":  # gets them from it
                noise = self.policy(obs[:, trial], ctx[:, trial], noise)[2].detach()
            params = adapt_eqs.adapt_tasks(
                adapt_eqs.AdaptationStep(self.policy, self.q_net, inner_lr, self.alpha,
                                         adaptation, first_order),
                adapt_eqs.TrialBuffers(obs[:, trial], ctx[:, trial], noise, trial_mask))
        j_meta = adapt_eqs.critic_meta_objective(params, self.policy, self.q_net, obs[:, test],
                                                 ctx[:, test], eps[:, test], self.alpha,
                                                 mask=test_mask)
        objective = j_meta
        if cfg["explore_weight"] > 0:
            objective = objective + cfg["explore_weight"] * adapt_eqs.critic_meta_objective(
                stacked, self.policy, self.q_net, obs[:, trial], ctx[:, trial], eps[:, trial],
                self.alpha, mask=trial_mask)
        return objective, j_meta

    def _trial_length(self, batch) -> int | None:
        """K·H if every sequence of the batch is complete (trials first, then the test)."""
        cut = self.cfg["trials"] * self.cfg["horizon"]
        if batch["mask"].shape[1] != self.replay.max_len or not bool(batch["mask"].all()):
            return None
        if batch["is_test"][:, :cut].any() or not batch["is_test"][:, cut:].all():
            return None
        return cut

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
        seqs = concat_phases(trial, test)
        self.replay.add(seqs, feats)
        self.env_steps += trial.n_steps + test.n_steps
        metrics: dict[str, float] = {"train/test_return": float(test.episode_returns().mean())}
        for k, r in enumerate(trial.episode_returns().mean(0).tolist(), start=1):
            metrics[f"train/trial_return_{k}"] = r
        if cfg["method"] != "random":
            metrics.update(self.critic_check(params, trial, test, seqs))
            metrics.update(self.meta_update(params, trial, test))
            losses: dict[str, list[float]] = {}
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
                    losses.setdefault(key, []).append(value)
            metrics.update({key: float(np.mean(v)) for key, v in losses.items()})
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
        metrics = {"test/return": float(test.episode_returns().mean()),
                   "test/return_unadapted": float(test_un.episode_returns().mean())}
        for k, r in enumerate(trial.episode_returns().mean(0).tolist(), start=1):
            metrics[f"trial/return_{k}"] = r
        trajectories = []
        for i, task in enumerate(tasks):
            trajectories.append({
                "task": task,
                "trials": [_episode(trial, i, e) for e in range(trial.episodes)],
                "test": _episode(test, i, 0),
                "test_unadapted": _episode(test_un, i, 0),
            })
        return metrics, trajectories


def _episode(phase: Phase, task: int, episode: int) -> dict:
    """One episode of one task as plain lists (observations incl. the last one, rewards)."""
    sl = slice(episode * phase.horizon, (episode + 1) * phase.horizon)
    valid = phase.valid[task, sl]
    obs = phase.obs[task, sl][valid]
    last = phase.next_obs[task, sl][valid][-1:]
    return {"obs": torch.cat([obs, last]).tolist(),
            "rewards": phase.rew[task, sl][valid].tolist(),
            "return": float(phase.rew[task, sl][valid].sum())}
