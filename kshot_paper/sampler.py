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
from dataclasses import dataclass, field, fields, replace

import numpy as np
import torch

from kshot_paper.networks import ContextEncoder, LSTMState
from kshot_paper.syncs import host_read, to_device

#: ``act(obs [N, O], context [N, C], eps [N, A]) -> (action, log_prob, pre_tanh)``, each ``[N, ·]``.
ActFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, ...]]


class NonFiniteActionError(FloatingPointError):
    """The policy gave a NaN or infinite action (its parameters are finite but too large)."""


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
    #: the same phase on the host, when this one's arrays were moved to a device (:meth:`to`)
    host: Phase | None = field(default=None, repr=False, compare=False)

    def to(self, device: torch.device | str) -> Phase:
        """This phase with its arrays on ``device`` (itself if they are there), keeping the
        host phase it came from (:meth:`on_host`): what Python reads of a phase, it reads there,
        waiting for no device."""
        device = torch.device(device)
        if device == self.obs.device:
            return self
        arrays = {f.name: getattr(self, f.name) for f in fields(self)
                  if isinstance(getattr(self, f.name), torch.Tensor)}
        if self.obs.device.type == "cpu":  # the usual way: from the host, in one transfer
            arrays = to_device(arrays, device)
        else:
            arrays = {k: v.to(device) for k, v in arrays.items()}
        return replace(self, **arrays, host=self.on_host())

    def on_host(self) -> Phase:
        """The phase on the host: the one this was moved from, or this one (the sampler's
        phases are made on the host)."""
        return self if self.host is None else self.host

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
        """Environment steps actually taken (counted on the host)."""
        return int(host_read(self.on_host().valid.sum(), "item"))


class ContextSource:
    """Where the agent's context comes from: the LSTM encoder (the method) or the true task."""

    def initial(self, n: int) -> tuple[torch.Tensor, object]:
        raise NotImplementedError

    def update(self, state, obs, act, rew, next_obs, active) -> tuple[torch.Tensor, object]:
        """The context after one transition per task; ``active`` (bool ``[N]``) marks the tasks
        that stepped, ``None`` when all of them did (the sampler knows which on the host)."""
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
        if active is not None:  # frozen tasks keep their state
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


@dataclass(frozen=True)
class PhaseSpec:
    """What one phase runs: ``episodes`` episodes of ``horizon`` steps on every env.

    ``reset_seeds`` is ``[episodes, N]``: every reset is seeded, so a rollout is a function of
    the seeds, the ε noise and the networks. ``noise(n)`` draws the ``[n, A]`` ε of one step.
    ``tasks`` (one per env) is set at the first reset; ``None`` keeps each env's current task.
    ``clock = (done, total)`` appends one feature to every observation: the fraction of the
    task's sequence of ``total`` steps still to come, ``(total − done − j) / total`` at slot j of
    this phase (``done`` steps came before it). It tells every network which episode of the
    sequence a state belongs to, which the environment's own observation does not.
    ``keep_infos`` keeps each valid step's ``info`` dict. ``device`` (default: the CPU) is where
    the networks live: the environments step on the CPU, each step's observations, rewards and
    active mask are copied to the device and the actions back, and the phase's arrays are on it.
    (The trainer acts with a host copy of its networks: its phases run on the CPU, and each
    step's reads of the actions wait for no device.)
    """

    episodes: int
    horizon: int
    reset_seeds: np.ndarray
    noise: Callable[[int], torch.Tensor]
    tasks: Sequence[dict] | None = None
    clock: tuple[int, int] | None = None
    keep_infos: bool = False
    device: torch.device | str | None = None

    def clock_at(self, j: int) -> float:
        """The clock feature at slot ``j`` of this phase."""
        done, total = self.clock
        return (total - done - j) / total


def sample_phase(
    envs: Sequence, act: ActFn, contexts: ContextSource, state, context: torch.Tensor,
    spec: PhaseSpec,
) -> tuple[Phase, object, torch.Tensor]:
    """Run the phase ``spec`` on every env, in lockstep, from the context source's ``state`` and
    ``context``. Returns the phase, the context source's final state and the final context."""
    return _Lockstep(envs, act, contexts, state, context, spec).run()


class _Lockstep:
    """One phase in progress: the envs, the agent, the buffers and the context carried along.

    Buffers are time-major, so that step j reads and writes contiguous ``[N, ·]`` rows in place
    (``obs[j]`` is what the networks see, with no copy); the numpy arrays share their memory and
    take the per-env writes. They are transposed to ``[N, E·H, ·]`` once, by :meth:`phase`.
    """

    def __init__(self, envs, act: ActFn, contexts: ContextSource, state, context, spec):
        self.envs, self.act, self.contexts, self.spec = envs, act, contexts, spec
        self.state, self.context = state, context
        n, t_total = len(envs), spec.episodes * spec.horizon
        self.n, self.env_dim = n, envs[0].observation_space.shape[0]
        obs_dim = self.env_dim + (spec.clock is not None)
        act_dim = envs[0].action_space.shape[0]
        self.dev = dev = torch.device("cpu" if spec.device is None else spec.device)
        # what the environments write is on the CPU; what the networks write on the device
        self.obs = torch.zeros(t_total, n, obs_dim)
        self.act_buf = torch.zeros(t_total, n, act_dim, device=dev)
        # s' and r of one step side by side, so that one copy takes both to the device
        self.step_in = torch.zeros(t_total, n, obs_dim + 1)
        self.next_obs, self.rew = self.step_in[..., :obs_dim], self.step_in[..., obs_dim]
        self.valid = torch.zeros(t_total, n, dtype=torch.bool)
        self.terminated = torch.zeros(t_total, n, dtype=torch.bool)
        self.eps = torch.zeros(t_total, n, act_dim, device=dev)
        self.pre_tanh = torch.zeros(t_total, n, act_dim, device=dev)
        self.ctx = torch.zeros(t_total, n, context.shape[-1], device=dev)
        self.obs_np, self.rew_np = host_read(self.obs), host_read(self.rew)
        self.next_np = host_read(self.next_obs)
        self.valid_np, self.term_np = host_read(self.valid), host_read(self.terminated)
        self.infos: list[list[dict]] = [[] for _ in range(n)]
        self.active_np = np.ones(n, bool)
        self.active = torch.from_numpy(self.active_np)  # shares memory: follows the updates
        self.active_dev = self.active  # on the device (on the CPU: the same tensor)
        self.obs_dev = self.obs[0]  # the current step's s on the device

    def run(self) -> tuple[Phase, object, torch.Tensor]:
        with torch.no_grad():
            for e in range(self.spec.episodes):
                self.episode(e)
        return self.phase(), self.state, self.context

    def episode(self, e: int) -> None:
        """Reset every env and step the active ones until the horizon or all have terminated."""
        horizon = self.spec.horizon
        j0 = e * horizon
        self.reset(e, j0)
        self.active_np[:] = True
        self.active_dev = self.active.to(self.dev)
        self.obs_dev = self.obs[j0].to(self.dev)
        stepping = list(range(self.n))  # the active tasks' indices
        for t in range(horizon):
            stepping = self.step(j0 + t, stepping)
            if not stepping:
                break
            if t + 1 < horizon:
                self.obs_np[j0 + t + 1] = self.next_np[j0 + t]  # (on the device: obs_dev)

    def reset(self, e: int, j0: int) -> None:
        """Seeded resets into slot ``j0``; the tasks are set at the phase's first reset."""
        tasks = self.spec.tasks
        for i, env in enumerate(self.envs):
            opts = {"task": tasks[i]} if (tasks is not None and e == 0) else None
            self.obs_np[j0, i, :self.env_dim], _ = env.reset(
                seed=int(self.spec.reset_seeds[e, i]), options=opts)
        if self.spec.clock is not None:
            self.obs_np[j0, :, self.env_dim] = self.spec.clock_at(j0)

    def step(self, j: int, stepping: list[int]) -> list[int]:
        """Slot ``j``: one batched action, the active envs stepped, the contexts updated.
        Returns the tasks still active (a terminated task is frozen for the episode's rest)."""
        eps = self.spec.noise(self.n)
        obs = self.obs_dev
        action, _, pre_tanh = self.act(obs, self.context, eps)
        action = action.to(self.dev)  # (the random reference acts on the CPU)
        # on the host already when the networks are (the trainer's host copy): no wait
        action_np = host_read(action) if self.dev.type == "cpu" else action.cpu().numpy()
        if not np.isfinite(action_np).all():
            raise NonFiniteActionError(f"non-finite action of the policy at step {j + 1} of "
                                       "the phase")
        ended = self.step_envs(j, stepping, action_np)
        self.act_buf[j], self.eps[j], self.pre_tanh[j], self.ctx[j] = (action, eps, pre_tanh,
                                                                       self.context)
        self.valid_np[j] = self.active_np
        moved = self.step_in[j].to(self.dev)  # the step's one upload: s' and r
        next_obs, rew = moved[:, :-1].contiguous(), moved[:, -1].contiguous()
        # None: every task stepped, which the host knows without reading the mask
        active = self.active_dev if len(stepping) < self.n else None
        self.context, self.state = self.contexts.update(
            self.state, obs, action, rew, next_obs, active)
        self.obs_dev = next_obs  # s_{t+1} = s'_t
        if ended:
            self.active_np &= ~self.term_np[j]
            self.active_dev = self.active.to(self.dev)
            stepping = np.flatnonzero(self.active_np).tolist()
        return stepping

    def step_envs(self, j: int, stepping: list[int], action_np: np.ndarray) -> bool:
        """Step the active envs into slot ``j``; whether any of them terminated."""
        if len(stepping) < self.n:  # a frozen task keeps its state: s' = s
            self.next_np[j] = self.obs_np[j]
        if self.spec.clock is not None:
            self.next_np[j, :, self.env_dim] = self.spec.clock_at(j + 1)
        ended = False
        for i in stepping:
            o2, r, term, _, info = self.envs[i].step(action_np[i])
            self.next_np[j, i, :self.env_dim], self.rew_np[j, i] = o2, r
            if term:
                self.term_np[j, i] = ended = True
            if self.spec.keep_infos:
                self.infos[i].append(info)
        return ended

    def phase(self) -> Phase:
        """The phase on the device; a phase moved there keeps the host's (:meth:`Phase.to`)."""
        def task_major(x: torch.Tensor) -> torch.Tensor:
            return x.transpose(0, 1).contiguous()

        host = Phase(
            obs=task_major(self.obs), act=task_major(self.act_buf), rew=task_major(self.rew),
            next_obs=task_major(self.next_obs), eps=task_major(self.eps),
            pre_tanh=task_major(self.pre_tanh), context=task_major(self.ctx),
            valid=task_major(self.valid), terminated=task_major(self.terminated),
            episodes=self.spec.episodes, horizon=self.spec.horizon, infos=self.infos)
        if self.dev.type == "cpu":
            return host
        # the arrays the networks wrote are on the device: the host phase gets copies
        on_host = {k: v.cpu() for k, v in (("act", host.act), ("eps", host.eps),
                                           ("pre_tanh", host.pre_tanh), ("context", host.context))}
        return replace(host, **on_host).to(self.dev)


def uniform_random_actor(low: np.ndarray, high: np.ndarray, rng: torch.Generator) -> ActFn:
    """The `random` reference: uniform actions in the box, ignoring state and context."""
    low_t = torch.as_tensor(low, dtype=torch.float32)
    span = torch.as_tensor(high, dtype=torch.float32) - low_t

    def act(obs, context, eps):
        a = low_t + span * torch.rand(obs.shape[0], low_t.shape[0], generator=rng)
        return a, torch.zeros(obs.shape[0]), torch.zeros_like(a)

    return act
