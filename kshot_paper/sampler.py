"""The K-shot sampler (section 4.1): N tasks stepped in lockstep, one batched forward per step.

On each task the agent runs episodes of horizon H *sequentially*; every transition is encoded
into the context, which carries over from one episode to the next (it is reset only for a new
task, by the caller passing a fresh encoder state). The same function runs the trial phase
(K episodes of the meta-policy μ_θ) and the test phase (one episode of the adapted policies
θ'_i, its context continuing from the trial phase).

All N tasks share one network forward per time step: the acting function receives ``[N, ·]``
observations and contexts. Environments are stepped in a plain loop (physics, not Python or
networks, should bound sampling). A task whose episode terminates early (Ant's unhealthy
state) is frozen — no step, no encoder update — until the others finish that episode; its
remaining slots are marked invalid, so a phase's arrays are ``[N, E·H]`` with a ``valid`` mask.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from kshot_paper.networks import ContextEncoder, LSTMState

#: ``act(obs [N, O], context [N, C], eps [N, A]) -> (action, log_prob, pre_tanh)``, each ``[N, ·]``.
ActFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, ...]]


@dataclass
class Phase:
    """Rollouts of N tasks for one phase; every array ``[N, E·H, ·]`` (slot = episode·H + t).

    ``context[:, j]`` is the context the agent acted on at slot j (it encodes every earlier valid
    transition of the task, trial episodes included). ``eps`` and ``pre_tanh`` are the noise
    and pre-squash value of each action (eq. 17 reuses ``eps``; the score-function paths use
    ``pre_tanh``).
    """

    obs: torch.Tensor
    act: torch.Tensor
    rew: torch.Tensor
    next_obs: torch.Tensor
    eps: torch.Tensor
    pre_tanh: torch.Tensor
    context: torch.Tensor
    valid: torch.Tensor  # bool [N, E·H]
    terminated: torch.Tensor  # bool [N, E·H]
    episodes: int
    horizon: int
    infos: list[list[dict]] = field(default_factory=list)  # per task, per valid step (if kept)

    @property
    def n_tasks(self) -> int:
        return self.obs.shape[0]

    def episode_returns(self) -> torch.Tensor:
        """``[N, E]`` undiscounted return of each episode (invalid slots count zero)."""
        r = (self.rew * self.valid).view(self.n_tasks, self.episodes, self.horizon)
        return r.sum(-1)

    def returns_to_go(self, gamma: float = 1.0) -> torch.Tensor:
        """``[N, E·H]`` reward-to-go within each episode (eq. 2's inner sum); 0 when invalid."""
        r = (self.rew * self.valid).view(self.n_tasks, self.episodes, self.horizon)
        out = torch.zeros_like(r)
        running = torch.zeros_like(r[..., 0])
        for t in range(self.horizon - 1, -1, -1):
            running = r[..., t] + gamma * running
            out[..., t] = running
        return out.view(self.n_tasks, -1)

    @property
    def n_steps(self) -> int:
        """Environment steps actually taken."""
        return int(self.valid.sum())


class ContextSource:
    """Where the agent's context comes from: the LSTM encoder (the method) or the true task."""

    def initial(self, n: int) -> tuple[torch.Tensor, object]:
        raise NotImplementedError

    def update(self, state, obs, act, rew, next_obs, active) -> tuple[torch.Tensor, object]:
        raise NotImplementedError


class EncoderContext(ContextSource):
    """c_{t+1} = enc_φ(s_t, a_t, r_t, s_{t+1} | c_t); c_0 = 0 for a new task (section 4.2)."""

    def __init__(self, encoder: ContextEncoder):
        self.encoder = encoder

    def initial(self, n: int):
        state = self.encoder.initial_state(n)
        return state[0][0].clone(), state

    @torch.no_grad()
    def update(self, state: LSTMState, obs, act, rew, next_obs, active):
        ctx, new = self.encoder.step(obs, act, rew, next_obs, state)
        if not bool(active.all()):  # frozen tasks keep their state
            m = active.view(1, -1, 1)
            new = (torch.where(m, new[0], state[0]), torch.where(m, new[1], state[1]))
            ctx = torch.where(active.view(-1, 1), ctx, state[0][0])
        return ctx, new


class OracleContext(ContextSource):
    """The `oracle` reference: the context is the true task's feature vector, constant."""

    def __init__(self, features: torch.Tensor):
        self.features = features

    def initial(self, n: int):
        if n != self.features.shape[0]:
            raise ValueError(f"oracle has features for {self.features.shape[0]} tasks, asked {n}")
        return self.features.clone(), None

    def update(self, state, obs, act, rew, next_obs, active):
        return self.features.clone(), None


def run_phase(
    envs: Sequence,
    act: ActFn,
    contexts: ContextSource,
    state,
    context: torch.Tensor,
    episodes: int,
    horizon: int,
    reset_seeds: np.ndarray,
    tasks: Sequence[dict] | None,
    noise: Callable[[int], torch.Tensor],
    keep_infos: bool = False,
) -> tuple[Phase, object, torch.Tensor]:
    """Run ``episodes`` episodes of ``horizon`` steps on every env, in lockstep.

    ``reset_seeds`` is ``[episodes, N]``: every reset is seeded, so a rollout is a function of
    the seeds, the ε noise and the networks. ``tasks`` (one per env) is set at the first reset;
    ``None`` keeps each env's current task. ``noise(n)`` draws the ``[n, A]`` ε of one step.
    Returns the phase, the context source's final state and the final context.
    """
    n = len(envs)
    t_total = episodes * horizon
    obs_dim = envs[0].observation_space.shape[0]
    act_dim = envs[0].action_space.shape[0]
    buf = {
        "obs": np.zeros((n, t_total, obs_dim), np.float32),
        "act": np.zeros((n, t_total, act_dim), np.float32),
        "rew": np.zeros((n, t_total), np.float32),
        "next_obs": np.zeros((n, t_total, obs_dim), np.float32),
        "valid": np.zeros((n, t_total), bool),
        "terminated": np.zeros((n, t_total), bool),
    }
    eps_buf = torch.zeros(n, t_total, act_dim)
    pre_buf = torch.zeros(n, t_total, act_dim)
    ctx_buf = torch.zeros(n, t_total, context.shape[-1])
    infos: list[list[dict]] = [[] for _ in range(n)]
    for e in range(episodes):
        obs = np.empty((n, obs_dim), np.float32)
        for i, env in enumerate(envs):
            opts = {"task": tasks[i]} if (tasks is not None and e == 0) else None
            obs[i], _ = env.reset(seed=int(reset_seeds[e, i]), options=opts)
        active = np.ones(n, bool)
        for t in range(horizon):
            j = e * horizon + t
            obs_t = torch.from_numpy(obs)
            eps = noise(n)
            with torch.no_grad():
                action, _, pre_tanh = act(obs_t, context, eps)
            action_np = action.numpy()
            next_obs = obs.copy()
            rew = np.zeros(n, np.float32)
            for i in np.flatnonzero(active):
                o2, r, term, trunc, info = envs[i].step(action_np[i])
                next_obs[i], rew[i] = o2, r
                buf["terminated"][i, j] = term
                if keep_infos:
                    infos[i].append(info)
            buf["obs"][:, j], buf["act"][:, j], buf["rew"][:, j] = obs, action_np, rew
            buf["next_obs"][:, j], buf["valid"][:, j] = next_obs, active
            eps_buf[:, j], pre_buf[:, j], ctx_buf[:, j] = eps, pre_tanh, context
            active_t = torch.from_numpy(active)
            context, state = contexts.update(
                state, obs_t, action, torch.from_numpy(rew), torch.from_numpy(next_obs), active_t
            )
            active &= ~buf["terminated"][:, j]
            obs = next_obs
            if not active.any():
                break
    phase = Phase(
        obs=torch.from_numpy(buf["obs"]),
        act=torch.from_numpy(buf["act"]),
        rew=torch.from_numpy(buf["rew"]),
        next_obs=torch.from_numpy(buf["next_obs"]),
        eps=eps_buf,
        pre_tanh=pre_buf,
        context=ctx_buf,
        valid=torch.from_numpy(buf["valid"]),
        terminated=torch.from_numpy(buf["terminated"]),
        episodes=episodes,
        horizon=horizon,
        infos=infos,
    )
    return phase, state, context


def uniform_random_actor(low: np.ndarray, high: np.ndarray, rng: torch.Generator) -> ActFn:
    """The `random` reference: uniform actions in the box, ignoring state and context."""
    low_t = torch.as_tensor(low, dtype=torch.float32)
    span = torch.as_tensor(high, dtype=torch.float32) - low_t

    def act(obs, context, eps):
        a = low_t + span * torch.rand(obs.shape[0], low_t.shape[0], generator=rng)
        return a, torch.zeros(obs.shape[0]), torch.zeros_like(a)

    return act
