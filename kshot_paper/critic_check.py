"""The critic check: how far Q_ψ is from the soft return the acting policies actually earned.

A diagnostic logged every iteration (``critic/q_*`` against ``critic/return_*``), used by no
update. :meth:`CriticCheck.critic_check` (a method of :class:`kshot_paper.trainer.KShotTrainer`)
evaluates the networks on the iteration's trial ⊕ test sequences and hands the numbers to the
functions here.
"""

from __future__ import annotations

import torch

from kshot_paper import adaptation as adapt_eqs
from kshot_paper.replay import concat_phases
from kshot_paper.sampler import Phase


def soft_returns(rew, log_prob, valid, stop, alpha: float, gamma: float) -> torch.Tensor:
    """``[N, T]`` Monte-Carlo soft returns G_t = r_t + Σ_{k≥1} γ^k (r_{t+k} − α log π_{t+k}).

    The target eq. (9) estimates for Q(s_t, a_t|c_t): the step's own entropy term is not in it.
    The sum stops after a step where ``stop`` is true (a termination, or an episode's end when
    the critic bootstraps there instead); invalid steps contribute nothing.
    """
    soft = torch.where(valid, rew - alpha * log_prob, torch.zeros_like(rew))
    w = torch.zeros_like(rew)
    running = torch.zeros(rew.shape[0], device=rew.device)
    for t in range(rew.shape[1] - 1, -1, -1):
        running = soft[:, t] + gamma * running * (~stop[:, t]).float()
        w[:, t] = running
    return w + alpha * log_prob * valid


def compare_with_returns(q, returns, valid, parts: dict[str, slice]) -> dict[str, float]:
    """Means of Q and of the soft return over the valid steps of each named part."""
    out = {}
    for name, sl in parts.items():
        m = valid[:, sl]
        out[f"critic/q_{name}"] = float(q[:, sl][m].mean())
        out[f"critic/return_{name}"] = float(returns[:, sl][m].mean())
    return out


class CriticCheck:
    """The critic check of :class:`~kshot_paper.trainer.KShotTrainer` (mixed into it)."""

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
