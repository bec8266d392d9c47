"""The replay buffer D of Algorithm 1, holding whole task sequences.

One entry is everything one task produced in one iteration — its K trial episodes followed by
its test episode — stored as the valid transitions in time order (padding only at the end), so
that the *current* encoder can recompute the contexts over the whole sequence (eq. 9 needs
c_t = enc(τ_{1:t-1}) and c_{t+1} = enc(τ_{1:t})).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from kshot_paper.sampler import Phase
from kshot_paper.syncs import host_read


def concat_phases(*phases: Phase) -> dict[str, torch.Tensor]:
    """Concatenate phases of the same N tasks along time; adds an ``episode_end`` flag and
    ``is_test``, true on the slots of the last phase (the test episode after the trials)."""
    keys = ("obs", "act", "rew", "next_obs", "valid", "terminated")
    out = {k: torch.cat([getattr(p, k) for p in phases], dim=1) for k in keys}
    out["is_test"] = torch.cat([torch.full_like(p.valid, i == len(phases) - 1)
                                for i, p in enumerate(phases)], dim=1)
    ends = []
    for p in phases:
        end = torch.zeros(p.n_tasks, p.episodes, p.horizon, dtype=torch.bool,
                          device=p.valid.device)
        v = p.valid.view(p.n_tasks, p.episodes, p.horizon)
        # the last valid slot of each episode
        last = v.long().cumsum(-1).argmax(-1, keepdim=True)
        end.scatter_(-1, last, True)
        ends.append((end & v).view(p.n_tasks, -1))
    out["episode_end"] = torch.cat(ends, dim=1)
    return out


class SequenceReplay:
    """A ring buffer of task sequences, each at most ``max_len`` transitions long."""

    FIELDS = ("obs", "act", "rew", "next_obs", "terminated", "episode_end", "is_test")

    def __init__(self, capacity: int, max_len: int, obs_dim: int, act_dim: int, task_dim: int):
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1 sequence, got {capacity}")
        self.capacity, self.max_len = capacity, max_len
        self.obs = np.zeros((capacity, max_len, obs_dim), np.float32)
        self.act = np.zeros((capacity, max_len, act_dim), np.float32)
        self.rew = np.zeros((capacity, max_len), np.float32)
        self.next_obs = np.zeros((capacity, max_len, obs_dim), np.float32)
        self.terminated = np.zeros((capacity, max_len), bool)
        self.episode_end = np.zeros((capacity, max_len), bool)
        self.is_test = np.zeros((capacity, max_len), bool)
        self.task = np.zeros((capacity, task_dim), np.float32)
        self.lengths = np.zeros(capacity, np.int64)
        self.size = 0
        self.cursor = 0

    def __len__(self) -> int:
        return self.size

    def add(self, seqs: dict[str, torch.Tensor], task_features: np.ndarray) -> None:
        """Add N sequences (``[N, T, ·]`` with a ``valid`` mask), compacting out invalid slots.
        The tensors are on the host (the sampler's phases are: the trainer adds those)."""
        seqs = {k: host_read(v) for k, v in seqs.items()}
        valid = seqs["valid"]
        for i in range(valid.shape[0]):
            idx = np.flatnonzero(valid[i])
            k, n = self.cursor, len(idx)
            if n > self.max_len:
                raise ValueError(f"sequence of {n} transitions exceeds max_len={self.max_len}")
            for name in self.FIELDS:
                arr = getattr(self, name)
                arr[k] = 0
                arr[k, :n] = seqs[name][i][idx]
            self.task[k] = task_features[i]
            self.lengths[k] = n
            self.cursor = (k + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """``batch`` whole sequences drawn uniformly with replacement, tensors ``[B, L, ·]``.

        L is the longest drawn sequence, not ``max_len``: the slots past it are padding in every
        row, and every update masks padding out, so cutting them changes no result and saves
        their computation (Ant's sequences end early whenever an episode terminates).
        """
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self.size, size=batch)
        lengths = self.lengths[idx]
        cut = int(lengths.max())
        out = {name: torch.from_numpy(getattr(self, name)[idx, :cut]) for name in self.FIELDS}
        out["task"] = torch.from_numpy(self.task[idx])
        out["lengths"] = torch.from_numpy(lengths)
        out["mask"] = torch.arange(cut)[None] < out["lengths"][:, None]
        return out

    def sample_transitions(self, n: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        """``n`` transitions drawn uniformly, with replacement, from every stored valid one.

        Each comes as a two-slot window ``[n, 2, ·]``: the transition and the slot after it in
        its sequence (``lengths`` is 1 where it is its sequence's last), which is all that
        :func:`bootstrap_inputs` needs to find its bootstrap state; ``task`` is ``[n, F]``.
        Windows make one copy of 2·n slots instead of whole sequences.
        """
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        lengths = self.lengths[:self.size]
        ends = np.cumsum(lengths)
        flat = rng.integers(0, ends[-1], size=n)
        seq = np.searchsorted(ends, flat, side="right")
        t = flat - (ends[seq] - lengths[seq])
        nxt = np.minimum(t + 1, self.max_len - 1)
        out = {name: torch.from_numpy(np.stack([getattr(self, name)[seq, t],
                                                getattr(self, name)[seq, nxt]], axis=1))
               for name in self.FIELDS}
        out["task"] = torch.from_numpy(self.task[seq])
        out["lengths"] = torch.from_numpy(np.minimum(lengths[seq] - t, 2))
        out["mask"] = torch.arange(2)[None] < out["lengths"][:, None]
        return out

    def nbytes(self) -> int:
        return sum(getattr(self, n).nbytes for n in (*self.FIELDS, "task", "lengths"))

    def state_dict(self) -> dict:
        fill = self.size
        state = {n: getattr(self, n)[:fill].copy() for n in (*self.FIELDS, "task", "lengths")}
        state.update(size=self.size, cursor=self.cursor)
        return state

    def load_state_dict(self, state: dict) -> None:
        fill = state["size"]
        for n in (*self.FIELDS, "task", "lengths"):
            getattr(self, n)[:fill] = state[n]
        self.size, self.cursor = state["size"], state["cursor"]


def bootstrap_inputs(
    batch: dict[str, torch.Tensor], across_episodes: bool, finite_horizon: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """The state to bootstrap V̂ from, and the not-done flag, for every stored transition.

    Within an episode the next state is s_{t+1}. At the end of a trial episode, with
    ``across_episodes`` the task's sequence is treated as one MDP (as RL² does): the bootstrap
    state is the next episode's first state, so a trial state is credited with what the agent
    later earns on the same task — the signal that makes exploring worth it. Without it an
    episode end is a truncation and bootstraps from its own final state. Only a termination
    (Ant's unhealthy state) that is not followed by another episode cuts the bootstrap.

    ``finite_horizon`` makes the horizon part of the MDP: its last step (the sequence's last
    with ``across_episodes``, each episode's last without) is terminal, as it is for an agent
    whose observation carries the remaining time (nav2d's does). Otherwise that step is a
    time-limit truncation and bootstraps from V̂ of a final state no update ever trains V on.
    """
    boot = batch["next_obs"].clone()
    not_done = (~batch["terminated"]).float()
    if across_episodes:
        lengths = batch["lengths"]
        pos = torch.arange(boot.shape[1], device=boot.device)[None]
        has_next = pos < (lengths[:, None] - 1)
        cross = batch["episode_end"] & has_next
        shifted = torch.roll(batch["obs"], shifts=-1, dims=1)
        boot = torch.where(cross.unsqueeze(-1), shifted, boot)
        not_done = torch.where(cross, torch.ones_like(not_done), not_done)
    if finite_horizon:
        if across_episodes:
            pos = torch.arange(boot.shape[1], device=boot.device)[None]
            last = pos == (batch["lengths"][:, None] - 1)
        else:
            last = batch["episode_end"]
        not_done = torch.where(last, torch.zeros_like(not_done), not_done)
    return boot, not_done


@dataclass(frozen=True)
class Transitions:
    """The transitions of one critic step (eqs. (9)-(10)), of any leading shape: s_t, a_t, r_t,
    the context c_t they were taken in, c_{t+1} for the bootstrap target, the state that target
    bootstraps from and whether it does (``not_done``, from :func:`bootstrap_inputs`)."""

    obs: torch.Tensor
    act: torch.Tensor
    rew: torch.Tensor
    c_t: torch.Tensor
    c_next: torch.Tensor
    boot_obs: torch.Tensor
    not_done: torch.Tensor

    def select(self, mask: torch.Tensor | tuple[torch.Tensor, ...]) -> Transitions:
        """The transitions where ``mask`` is true (or at the indices of its true entries, as
        ``mask.nonzero().unbind(1)`` gives them), gathered into one ``[n, ·]`` batch."""
        return Transitions(*(getattr(self, f.name)[mask] for f in fields(self)))
