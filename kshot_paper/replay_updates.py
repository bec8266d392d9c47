"""Updates of θ, ψ, η and φ from the replay buffer D beyond Algorithm 1's own: off-policy
additions (PEARL trains from replay) that :meth:`kshot_paper.trainer.KShotTrainer.iterate` runs
in its critic loop, on the trainer's networks, optimizers and random streams.

- ``batch_transitions``: each critic step on independent transitions drawn from D (a PEARL-style
  batch, :meth:`ReplayUpdates.transition_batch`) instead of on whole sequences; for a method
  that does not adapt, SAC's own policy step J^SAC on the same states.
- ``replay_meta_updates``: extra meta-updates on stored sequences
  (:meth:`ReplayUpdates.replay_meta_update`): θ'_i adapted on a sequence's trial part by
  eq. (17), the critic outer objective on its test part.
"""

from __future__ import annotations

import torch

from kshot_paper import adaptation as adapt_eqs
from kshot_paper.replay import Transitions, bootstrap_inputs
from kshot_paper.syncs import host_read, to_device


class ReplayUpdates:
    """The replay updates of :class:`~kshot_paper.trainer.KShotTrainer` (mixed into it)."""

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
            win = to_device(self.replay.sample_transitions(n, self.rngs.np), self.device)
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
                    c_next = self.encode(self.encoder_target, batch)[:, 1:]
            self._encoded = (batch, ctx_all.detach(), c_next.detach(), boot_obs, not_done)
        slots = batch["host"]["mask"].nonzero()  # [valid, 2]: (sequence, t), on the host
        pick = torch.from_numpy(self.rngs.np.integers(0, slots.shape[0], size=n))
        b, t = to_device({"slots": slots[pick]}, self.device)["slots"].unbind(1)
        step = Transitions(batch["obs"][b, t], batch["act"][b, t], batch["rew"][b, t],
                           ctx_all[b, t], c_next[b, t], boot_obs[b, t], not_done[b, t])
        return step, batch, ctx_all

    def transition_updates(self, meta: bool, reuse: bool = False) -> dict[str, torch.Tensor]:
        """One critic step on :meth:`transition_batch` (``reuse``: of the sequences encoded
        last), then (``meta``) one θ step: SAC's own policy step J^SAC on the same states for
        a method that does not adapt (the oracle, context only), the replay meta-update on the
        whole sequences for one that does."""
        step, batch, ctx_all = self.transition_batch(reuse)
        eps = to_device({"eps": torch.randn(step.obs.shape[0], self.act_dim,
                                            generator=self.rngs.torch)}, self.device)["eps"]
        update = self.critic_step(step, eps)
        if meta and self.cfg["adaptation"] == "none":
            update.update(self.transition_policy_update(step.obs, step.c_t))
        elif meta:
            update.update(self.replay_meta_update(batch, ctx_all))
        return update

    def transition_policy_update(self, obs, ctx) -> dict[str, torch.Tensor]:
        """SAC's policy step on independent transitions: ascend J^SAC(θ) = mean of
        Q(s, ã) − α log π_θ(ã|s, c) (eq. 6, reparameterized) over them, contexts detached."""
        eps = to_device({"eps": torch.randn(obs.shape[0], self.act_dim,
                                            generator=self.rngs.torch)}, self.device)["eps"]
        objective = adapt_eqs.critic_meta_objective(
            self.stacked_theta(1), self.policy, self.q_net, obs[None], ctx.detach()[None],
            eps[None], self.alpha)
        self._ascend_theta(objective, "the policy step (eq. 6)", "objective")
        return {"loss/meta_replay": -objective.detach()}

    def _ascend_theta(self, objective: torch.Tensor, where: str, name: str) -> None:
        """One Adam step of θ up ``objective``, refusing a non-finite objective or θ (at the
        next flush of the finiteness checks)."""
        self.checks.values(self._at(where), **{name: objective})
        self.policy_opt.zero_grad(set_to_none=True)
        (-objective).backward()
        self._clip(self.policy.parameters())
        self.policy_opt.step()
        self.checks.parameters(self._at(where), policy=self.policy)

    def replay_meta_update(self, batch, ctx_all, split: bool = True) -> dict[str, torch.Tensor]:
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
        return {"loss/meta_replay": -j_meta.detach()}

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
        """K·H if every sequence of the batch is complete (trials first, then the test); read
        from the batch's host tensors when it has them."""
        cut = self.cfg["trials"] * self.cfg["horizon"]
        if batch["mask"].shape[1] != self.replay.max_len or not self._all_valid(batch):
            return None
        host = batch.get("host")
        if host is None:
            is_test = batch["is_test"]
            split = not bool(is_test[:, :cut].any()) and bool(is_test[:, cut:].all())
        else:
            is_test = host_read(host["is_test"])
            split = not is_test[:, :cut].any() and is_test[:, cut:].all()
        return cut if split else None
