"""The K-shot sampler (section 4.1): N tasks stepped in lockstep, one batched forward per step.

On each task the agent runs episodes of horizon H *sequentially*; every transition is encoded
into the context, which carries over from one episode to the next (it is reset only for a new
task, by the caller passing a fresh encoder state). The same function runs the trial phase
(K episodes of the meta-policy μ_θ) and the test phase (one episode of the adapted policies
θ'_i, its context continuing from the trial phase).

All N tasks share one network forward per time step: the acting function receives ``[N, ·]``
observations and contexts. Environments are stepped in a plain loop that writes into
preallocated buffers, so that besides the physics little but that forward costs (``python -m
kshot_paper.bench`` measures how much). A task whose episode terminates early (Ant's unhealthy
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
    clock: tuple[int, int] | None = None,
) -> tuple[Phase, object, torch.Tensor]:
    """Run ``episodes`` episodes of ``horizon`` steps on every env, in lockstep.

    ``reset_seeds`` is ``[episodes, N]``: every reset is seeded, so a rollout is a function of
    the seeds, the ε noise and the networks. ``tasks`` (one per env) is set at the first reset;
    ``None`` keeps each env's current task. ``noise(n)`` draws the ``[n, A]`` ε of one step.
    ``clock = (done, total)`` appends one feature to every observation: the fraction of the
    task's sequence of ``total`` steps still to come, ``(total − done − j) / total`` at slot j of
    this phase (``done`` steps came before it). It tells every network which episode of the
    sequence a state belongs to, which the environment's own observation does not.
    Returns the phase, the context source's final state and the final context.
    """
    n = len(envs)
    t_total = episodes * horizon
    env_dim = envs[0].observation_space.shape[0]
    obs_dim = env_dim + (clock is not None)
    act_dim = envs[0].action_space.shape[0]
    # Time-major buffers, so that step j reads and writes contiguous [N, ·] rows in place
    # (``obs[j]`` is what the networks see, with no copy); the numpy arrays share their memory
    # and take the per-env writes. Transposed to [N, E·H, ·] once at the end.
    obs = torch.zeros(t_total, n, obs_dim)
    act_buf = torch.zeros(t_total, n, act_dim)
    rew = torch.zeros(t_total, n)
    next_obs = torch.zeros(t_total, n, obs_dim)
    valid = torch.zeros(t_total, n, dtype=torch.bool)
    terminated = torch.zeros(t_total, n, dtype=torch.bool)
    eps_buf = torch.zeros(t_total, n, act_dim)
    pre_buf = torch.zeros(t_total, n, act_dim)
    ctx_buf = torch.zeros(t_total, n, context.shape[-1])
    obs_np, rew_np, next_np = obs.numpy(), rew.numpy(), next_obs.numpy()
    valid_np, term_np = valid.numpy(), terminated.numpy()
    infos: list[list[dict]] = [[] for _ in range(n)]
    active_np = np.ones(n, bool)
    active = torch.from_numpy(active_np)  # shares memory: follows the in-place updates
    with torch.no_grad():
        for e in range(episodes):
            j0 = e * horizon
            for i, env in enumerate(envs):
                opts = {"task": tasks[i]} if (tasks is not None and e == 0) else None
                obs_np[j0, i, :env_dim], _ = env.reset(seed=int(reset_seeds[e, i]),
                                                       options=opts)
            if clock is not None:
                obs_np[j0, :, env_dim] = (clock[1] - clock[0] - j0) / clock[1]
            active_np[:] = True
            stepping = list(range(n))  # the active tasks' indices
            for t in range(horizon):
                j = j0 + t
                eps = noise(n)
                action, _, pre_tanh = act(obs[j], context, eps)
                action_np = action.numpy()
                if len(stepping) < n:  # a frozen task keeps its state: s' = s
                    next_np[j] = obs_np[j]
                ended = False
                if clock is not None:
                    next_np[j, :, env_dim] = (clock[1] - clock[0] - j - 1) / clock[1]
                for i in stepping:
                    o2, r, term, _, info = envs[i].step(action_np[i])
                    next_np[j, i, :env_dim], rew_np[j, i] = o2, r
                    if term:
                        term_np[j, i] = ended = True
                    if keep_infos:
                        infos[i].append(info)
                act_buf[j], eps_buf[j], pre_buf[j], ctx_buf[j] = action, eps, pre_tanh, context
                valid_np[j] = active_np
                context, state = contexts.update(state, obs[j], action, rew[j], next_obs[j],
                                                 active)
                if ended:
                    active_np &= ~term_np[j]
                    stepping = np.flatnonzero(active_np).tolist()
                    if not stepping:
                        break
                if t + 1 < horizon:
                    obs_np[j + 1] = next_np[j]

    def task_major(x: torch.Tensor) -> torch.Tensor:
        return x.transpose(0, 1).contiguous()

    phase = Phase(
        obs=task_major(obs),
        act=task_major(act_buf),
        rew=task_major(rew),
        next_obs=task_major(next_obs),
        eps=task_major(eps_buf),
        pre_tanh=task_major(pre_buf),
        context=task_major(ctx_buf),
        valid=task_major(valid),
        terminated=task_major(terminated),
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
